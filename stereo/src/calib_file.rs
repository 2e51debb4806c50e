//! Calibration files: stereoct's TOML, Vic-3D's `cal.xml` and OpenCV's stereo YAML.
//!
//! - **Vic-3D** (`<calibration><camera id="0">cx cy fx fy fs k1 k2 k3<orientation>alpha beta
//!   gamma tx ty tz</orientation></camera>...`): each camera's world-to-camera pose as
//!   Cardan-Bryant angles in degrees, `R = Rz(gamma) Ry(beta) Rx(alpha)`, and a translation in
//!   mm; the world is the target's frame. This is how DICe (`src/core/DICe_CameraSystem.cpp`)
//!   reads these files. `fs` is taken as the skew in pixels (DICe adds `fs * y` to the image
//!   x) and k1..k3 as the radial terms of r^2, r^4, r^6; the format has no tangential terms.
//!   The image size comes from a `<polygonmask width= height=>` when there is one.
//! - **OpenCV** (`cv::FileStorage` YAML as `stereoCalibrate` samples write it): camera
//!   matrices `M1`/`K1`/`cameraMatrix1`, distortion `D1`/`distCoeffs1` (k1 k2 p1 p2 [k3]),
//!   same with 2 for the right camera, and `R`, `T` mapping left-camera to right-camera
//!   coordinates; the world is the left camera's frame and `T` is taken to be in mm.
//! - **stereoct TOML**: both cameras with their world-to-camera rotation matrix, written and
//!   read losslessly.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::{
    Camera, Distortion, Intrinsics, StereoPair, cardan_deg_from_rotation, rotation_from_cardan_deg,
};
use crate::error::{Result, StereoError};

/// The calibration formats this module reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibrationFormat {
    Toml,
    Vic3dXml,
    OpenCvYaml,
}

/// Reads a calibration in any of the three formats, chosen by content (then extension).
pub fn read_calibration(path: &Path) -> Result<StereoPair> {
    let bytes = std::fs::read(path).map_err(|source| StereoError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // Vic-3D writes ISO-8859-1; every byte maps to the same code point.
    let text = match String::from_utf8(bytes) {
        Ok(s) => s,
        Err(e) => e.into_bytes().iter().map(|&b| b as char).collect(),
    };
    parse_calibration(path, &text)
}

/// [`read_calibration`] on text already in memory (`path` names it in errors).
pub fn parse_calibration(path: &Path, text: &str) -> Result<StereoPair> {
    let pair = match detect(path, text) {
        CalibrationFormat::Toml => parse_toml(path, text)?,
        CalibrationFormat::Vic3dXml => parse_vic3d_xml(path, text)?,
        CalibrationFormat::OpenCvYaml => parse_opencv_yaml(path, text)?,
    };
    if !pair.is_valid() {
        return Err(StereoError::calibration(
            path,
            "a camera has a non-finite number, a focal length <= 0 or a rotation that is not one",
        ));
    }
    Ok(pair)
}

fn detect(path: &Path, text: &str) -> CalibrationFormat {
    let head = text.trim_start_matches('\u{feff}').trim_start();
    if head.starts_with('<') {
        return CalibrationFormat::Vic3dXml;
    }
    if head.starts_with("%YAML") || head.contains("!!opencv-matrix") {
        return CalibrationFormat::OpenCvYaml;
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("xml") => CalibrationFormat::Vic3dXml,
        Some(e) if e.eq_ignore_ascii_case("yml") || e.eq_ignore_ascii_case("yaml") => {
            CalibrationFormat::OpenCvYaml
        }
        _ => CalibrationFormat::Toml,
    }
}

fn numbers(path: &Path, what: &str, text: &str) -> Result<Vec<f64>> {
    text.split_whitespace()
        .map(|t| {
            t.parse::<f64>().map_err(|_| {
                StereoError::calibration(path, format!("{what}: {t:?} is not a number"))
            })
        })
        .collect()
}

/// Parses a Vic-3D `cal.xml` (or a project file holding a `<calibration>`).
pub fn parse_vic3d_xml(path: &Path, text: &str) -> Result<StereoPair> {
    let opts = roxmltree::ParsingOptions {
        allow_dtd: true,
        ..Default::default()
    };
    let doc = roxmltree::Document::parse_with_options(text, opts)
        .map_err(|e| StereoError::calibration(path, format!("not well-formed XML: {e}")))?;
    let cal = doc
        .descendants()
        .find(|n| n.has_tag_name("calibration"))
        .ok_or_else(|| StereoError::calibration(path, "no <calibration> element"))?;
    let mut cams: Vec<(i64, Camera)> = Vec::new();
    for node in cal.children().filter(|n| n.has_tag_name("camera")) {
        let id: i64 = node
            .attribute("id")
            .and_then(|s| s.trim().parse().ok())
            .unwrap_or(cams.len() as i64);
        let what = format!("camera {id}");
        // The intrinsics are the camera's own text before <orientation>.
        let own: String = node
            .children()
            .filter(|c| c.is_text())
            .filter_map(|c| c.text())
            .collect::<Vec<_>>()
            .join(" ");
        let k = numbers(path, &what, &own)?;
        if k.len() != 8 {
            return Err(StereoError::calibration(
                path,
                format!(
                    "{what}: expected 8 numbers (cx cy fx fy fs k1 k2 k3), found {}",
                    k.len()
                ),
            ));
        }
        let orient = node
            .children()
            .find(|c| c.has_tag_name("orientation"))
            .and_then(|c| c.text())
            .ok_or_else(|| StereoError::calibration(path, format!("{what}: no <orientation>")))?;
        let o = numbers(path, &format!("{what} orientation"), orient)?;
        if o.len() != 6 {
            return Err(StereoError::calibration(
                path,
                format!(
                    "{what} orientation: expected 6 numbers (alpha beta gamma tx ty tz), found {}",
                    o.len()
                ),
            ));
        }
        cams.push((
            id,
            Camera {
                intrinsics: Intrinsics {
                    cx: k[0],
                    cy: k[1],
                    fx: k[2],
                    fy: k[3],
                    skew: k[4],
                },
                distortion: Distortion {
                    k1: k[5],
                    k2: k[6],
                    k3: k[7],
                    p1: 0.0,
                    p2: 0.0,
                },
                rotation: rotation_from_cardan_deg(o[0], o[1], o[2]),
                translation_mm: Vector3::new(o[3], o[4], o[5]),
            },
        ));
    }
    cams.sort_by_key(|c| c.0);
    if cams.len() != 2 {
        return Err(StereoError::calibration(
            path,
            format!("a stereo calibration needs 2 cameras, found {}", cams.len()),
        ));
    }
    let size = doc
        .descendants()
        .find(|n| n.has_tag_name("polygonmask"))
        .and_then(|n| {
            let w = n.attribute("width")?.trim().parse().ok()?;
            let h = n.attribute("height")?.trim().parse().ok()?;
            Some([w, h])
        });
    Ok(StereoPair {
        cameras: [cams[0].1, cams[1].1],
        image_size: size,
        reprojection_error_px: None,
    })
}

/// Writes a Vic-3D `cal.xml`. Fails when a camera has tangential distortion, which the
/// format cannot hold.
pub fn to_vic3d_xml(pair: &StereoPair) -> Result<String> {
    let mut s = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<!DOCTYPE vpml>\n");
    s.push_str("<project>\n <calibration lri=\"calibration\">\n");
    for (id, c) in pair.cameras.iter().enumerate() {
        let (k, d) = (&c.intrinsics, &c.distortion);
        if d.p1 != 0.0 || d.p2 != 0.0 {
            return Err(StereoError::Input(format!(
                "camera {id} has tangential distortion (p1, p2), which a Vic-3D cal.xml cannot hold"
            )));
        }
        let a = cardan_deg_from_rotation(&c.rotation);
        let t = &c.translation_mm;
        // 17 significant digits: read back, every number is the same f64.
        let _ = writeln!(
            s,
            "  <camera id=\"{id}\">{:.16e} {:.16e} {:.16e} {:.16e} {:.16e} {:.16e} {:.16e} {:.16e}<orientation>{:.16e} {:.16e} {:.16e} {:.16e} {:.16e} {:.16e}</orientation>\n  </camera>",
            k.cx, k.cy, k.fx, k.fy, k.skew, d.k1, d.k2, d.k3, a[0], a[1], a[2], t.x, t.y, t.z
        );
    }
    s.push_str(" </calibration>\n");
    if let Some([w, h]) = pair.image_size {
        let _ = writeln!(
            s,
            " <projectaois lri=\"projectaois\">\n  <aoinode lri=\"aoinode\">\n   <polygonmask width=\"{w}\" height=\"{h}\" lri=\"polygonmask\"/>\n  </aoinode>\n </projectaois>"
        );
    }
    s.push_str("</project>\n");
    Ok(s)
}

/// One `!!opencv-matrix` or scalar/sequence value of an OpenCV YAML file.
#[derive(Debug)]
struct YamlMatrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

/// Top-level keys of a `cv::FileStorage` YAML file: matrices, numbers and flow sequences.
fn opencv_yaml_values(path: &Path, text: &str) -> Result<HashMap<String, YamlMatrix>> {
    let mut out = HashMap::new();
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i];
        i += 1;
        let trimmed = line.trim_end();
        if trimmed.is_empty()
            || trimmed.starts_with('%')
            || trimmed.starts_with('#')
            || trimmed.starts_with("---")
            || line.starts_with(' ')
        {
            continue;
        }
        let Some((key, rest)) = trimmed.split_once(':') else {
            continue;
        };
        let key = key.trim().to_string();
        let rest = rest.trim();
        if rest.starts_with("!!opencv-matrix") {
            // The block: indented `rows:`, `cols:`, `dt:`, `data: [ ... ]` (may wrap lines).
            let mut block = String::new();
            while i < lines.len() && (lines[i].starts_with(' ') || lines[i].trim().is_empty()) {
                block.push_str(lines[i]);
                block.push('\n');
                i += 1;
            }
            let field = |name: &str| -> Option<usize> {
                block.lines().find_map(|l| {
                    let (k, v) = l.trim().split_once(':')?;
                    (k.trim() == name).then(|| v.trim().parse().ok())?
                })
            };
            let (Some(rows), Some(cols)) = (field("rows"), field("cols")) else {
                return Err(StereoError::calibration(
                    path,
                    format!("{key}: matrix without rows or cols"),
                ));
            };
            let data = block
                .split_once("data:")
                .and_then(|(_, d)| {
                    let d = d.trim_start().strip_prefix('[')?;
                    Some(d.split_once(']')?.0.to_string())
                })
                .ok_or_else(|| StereoError::calibration(path, format!("{key}: no data: [...]")))?;
            let data = numbers(path, &key, &data.replace(',', " "))?;
            if data.len() != rows * cols {
                return Err(StereoError::calibration(
                    path,
                    format!("{key}: {rows} x {cols} matrix with {} values", data.len()),
                ));
            }
            out.insert(key, YamlMatrix { rows, cols, data });
        } else if let Some(seq) = rest.strip_prefix('[') {
            let seq = seq.trim_end_matches(']');
            if let Ok(data) = numbers(path, &key, &seq.replace(',', " ")) {
                out.insert(
                    key,
                    YamlMatrix {
                        rows: 1,
                        cols: data.len(),
                        data,
                    },
                );
            }
        } else if let Ok(v) = rest.parse::<f64>() {
            out.insert(
                key,
                YamlMatrix {
                    rows: 1,
                    cols: 1,
                    data: vec![v],
                },
            );
        }
    }
    Ok(out)
}

/// Parses OpenCV stereo calibration YAML (see the module docs for the keys).
pub fn parse_opencv_yaml(path: &Path, text: &str) -> Result<StereoPair> {
    let values = opencv_yaml_values(path, text)?;
    let get = |names: &[&str]| names.iter().find_map(|n| values.get(*n));
    let need = |names: &[&str], rows: usize, cols: usize| -> Result<&YamlMatrix> {
        let m = get(names).ok_or_else(|| {
            StereoError::calibration(path, format!("no {} (or {:?})", names[0], &names[1..]))
        })?;
        if m.rows * m.cols != rows * cols {
            return Err(StereoError::calibration(
                path,
                format!(
                    "{}: expected {rows} x {cols}, found {} x {}",
                    names[0], m.rows, m.cols
                ),
            ));
        }
        Ok(m)
    };
    let camera = |k: &[&str], d: &[&str]| -> Result<(Intrinsics, Distortion)> {
        let k = need(k, 3, 3)?;
        let dm = get(d).ok_or_else(|| StereoError::calibration(path, format!("no {}", d[0])))?;
        let dv = &dm.data;
        if dv.len() < 4 {
            return Err(StereoError::calibration(
                path,
                format!(
                    "{}: needs at least k1 k2 p1 p2, found {} values",
                    d[0],
                    dv.len()
                ),
            ));
        }
        if dv.iter().skip(5).any(|&v| v != 0.0) {
            return Err(StereoError::calibration(
                path,
                format!(
                    "{}: the rational or thin-prism terms (k4 and after) are not supported",
                    d[0]
                ),
            ));
        }
        Ok((
            Intrinsics {
                fx: k.data[0],
                skew: k.data[1],
                cx: k.data[2],
                fy: k.data[4],
                cy: k.data[5],
            },
            Distortion {
                k1: dv[0],
                k2: dv[1],
                p1: dv[2],
                p2: dv[3],
                k3: dv.get(4).copied().unwrap_or(0.0),
            },
        ))
    };
    let left = camera(
        &["M1", "K1", "cameraMatrix1", "camera_matrix_left"],
        &["D1", "distCoeffs1", "dist1", "dist_coeffs_left"],
    )?;
    let right = camera(
        &["M2", "K2", "cameraMatrix2", "camera_matrix_right"],
        &["D2", "distCoeffs2", "dist2", "dist_coeffs_right"],
    )?;
    let r = need(&["R"], 3, 3)?;
    let t = need(&["T"], 3, 1)?;
    let rot = Matrix3::from_row_slice(&r.data);
    let mut pair = StereoPair::from_relative(left, right, rot, Vector3::from_column_slice(&t.data));
    let dim = |names: &[&str]| get(names).and_then(|m| m.data.first().copied());
    pair.image_size = match (
        dim(&["image_width", "width"]),
        dim(&["image_height", "height"]),
    ) {
        (Some(w), Some(h)) => Some([w as u32, h as u32]),
        _ => get(&["imageSize", "image_size"])
            .filter(|m| m.data.len() == 2)
            .map(|m| [m.data[0] as u32, m.data[1] as u32]),
    };
    pair.reprojection_error_px = dim(&["rms", "reprojection_error", "RMS"]);
    Ok(pair)
}

#[derive(Serialize, Deserialize)]
struct TomlCamera {
    intrinsics: Intrinsics,
    #[serde(default)]
    distortion: Distortion,
    /// World to camera, rows.
    rotation: [[f64; 3]; 3],
    translation_mm: [f64; 3],
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TomlCalibration {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    image_size: Option<[u32; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    reprojection_error_px: Option<f64>,
    left: TomlCamera,
    right: TomlCamera,
}

impl From<&Camera> for TomlCamera {
    fn from(c: &Camera) -> Self {
        let r = &c.rotation;
        TomlCamera {
            intrinsics: c.intrinsics,
            distortion: c.distortion,
            rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
            translation_mm: [c.translation_mm.x, c.translation_mm.y, c.translation_mm.z],
        }
    }
}

impl From<&TomlCamera> for Camera {
    fn from(c: &TomlCamera) -> Self {
        let r = &c.rotation;
        Camera {
            intrinsics: c.intrinsics,
            distortion: c.distortion,
            rotation: Matrix3::new(
                r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
            ),
            translation_mm: Vector3::from(c.translation_mm),
        }
    }
}

/// stereoct's calibration TOML.
pub fn to_toml(pair: &StereoPair) -> String {
    let t = TomlCalibration {
        image_size: pair.image_size,
        reprojection_error_px: pair.reprojection_error_px,
        left: (&pair.cameras[0]).into(),
        right: (&pair.cameras[1]).into(),
    };
    let body = toml::to_string(&t).unwrap_or_default();
    format!(
        "# stereoct calibration: per camera the world-to-camera pose (x_cam = R X + t, mm), \
         pixels with (0, 0) at the centre of the top-left pixel.\n{body}"
    )
}

/// Parses stereoct's calibration TOML.
pub fn parse_toml(path: &Path, text: &str) -> Result<StereoPair> {
    let t: TomlCalibration = toml::from_str(text)
        .map_err(|e| StereoError::calibration(path, format!("not a stereoct calibration: {e}")))?;
    Ok(StereoPair {
        cameras: [(&t.left).into(), (&t.right).into()],
        image_size: t.image_size,
        reprojection_error_px: t.reprojection_error_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;

    fn sample() -> StereoPair {
        StereoPair::looking_down(
            11328.0,
            [4240, 2824],
            600.0,
            676.0,
            Distortion {
                k1: -0.12,
                k2: 0.3,
                k3: -1.5,
                p1: 0.0,
                p2: 0.0,
            },
        )
    }

    fn same_meaning(a: &StereoPair, b: &StereoPair) {
        // Equal in meaning: every world point projects to the same pixel in both.
        for &(x, y, z) in &[(0.0, 0.0, 0.0), (40.0, -30.0, 1.0), (-50.0, 20.0, -2.0)] {
            let w = Vector3::new(x, y, z);
            for i in 0..2 {
                let pa = a.cameras[i].project(&w).expect("a");
                let pb = b.cameras[i].project(&w).expect("b");
                assert!((pa - pb).norm() < 1e-8, "camera {i}: {pa} vs {pb}");
            }
        }
        assert_eq!(a.image_size, b.image_size);
        for (ca, cb) in a.cameras.iter().zip(&b.cameras) {
            assert_eq!(ca.intrinsics, cb.intrinsics);
            assert_eq!(ca.distortion, cb.distortion);
            assert!((ca.rotation - cb.rotation).norm() < 1e-14);
            assert!((ca.translation_mm - cb.translation_mm).norm() < 1e-12);
        }
    }

    #[test]
    fn vic3d_xml_write_read_same_meaning() {
        let p = sample();
        let xml = to_vic3d_xml(&p).expect("writes");
        let q = parse_calibration(Path::new("cal.xml"), &xml).expect("reads");
        same_meaning(&p, &q);
        // And once more: writing what was read gives the same text.
        assert_eq!(to_vic3d_xml(&q).expect("writes"), xml);
    }

    #[test]
    fn vic3d_xml_as_vic3d_writes_it() {
        // The layout of a Vic-3D project file (values of a public DICe test file).
        let xml = r#"<?xml version="1.0" encoding="ISO-8859-1"?>
<!DOCTYPE vpml>
<project dir="C:/data">
 <calibration lri="calibration">
  <camera id="0">6.389130236e+02 4.072947410e+02 2.468528613e+03 2.468253027e+03 -1.711976745e-01 6.384132162e-02 0.000000000e+00 0.000000000e+00<orientation>1.799648062e+02 9.015158049e+00 3.368301490e-02 -6.322727157e+01 -3.371514296e-01 1.870517821e+01</orientation>
  </camera>
  <camera id="1">6.286069607e+02 3.945705260e+02 2.377107751e+03 2.376915841e+03 8.978417541e-02 6.198448417e-02 0.000000000e+00 0.000000000e+00<orientation>-1.799590220e+02 -9.015133814e+00 -3.968800176e-02 6.484254707e+01 -8.762002049e-01 1.534897551e+01</orientation>
  </camera>
 </calibration>
 <projectaois lri="projectaois"><aoinode img="a_0.tif" lri="aoinode">
   <polygonmask width="1280" height="800" lri="polygonmask"></polygonmask></aoinode></projectaois>
</project>"#;
        let p = parse_calibration(Path::new("x.xml"), xml).expect("reads");
        let c0 = &p.cameras[0];
        assert_eq!(c0.intrinsics.cx, 638.9130236);
        assert_eq!(c0.intrinsics.fy, 2468.253027);
        assert_eq!(c0.intrinsics.skew, -0.1711976745);
        assert_eq!(c0.distortion.k1, 0.06384132162);
        assert_eq!(p.image_size, Some([1280, 800]));
        // A converging rig about 128 mm wide, toed in by ~9 degrees each: the optical axes
        // pass within a few mm of each other some 400 mm out, which both cameras then see
        // near their image centres.
        let b = p.baseline_mm();
        assert!(b > 100.0 && b < 160.0, "baseline {b}");
        let axis = |c: &Camera| c.ray(Point2::new(c.intrinsics.cx, c.intrinsics.cy));
        let ((o0, d0), (o1, d1)) = (axis(&p.cameras[0]), axis(&p.cameras[1]));
        let w = o0 - o1;
        let (bb, d, e) = (d0.dot(&d1), d0.dot(&w), d1.dot(&w));
        let den = 1.0 - bb * bb;
        let (s0, s1) = ((bb * e - d) / den, (e - bb * d) / den);
        let (a0, a1) = (o0 + d0 * s0, o1 + d1 * s1);
        assert!(
            (a0 - a1).norm() < 10.0,
            "axes {} mm apart",
            (a0 - a1).norm()
        );
        assert!(s0 > 300.0 && s0 < 600.0, "convergence at {s0} mm");
        for c in &p.cameras {
            let px = c.project(&((a0 + a1) / 2.0)).expect("in front");
            assert!(
                (px.x - 640.0).abs() < 100.0 && (px.y - 400.0).abs() < 100.0,
                "{px}"
            );
        }
    }

    #[test]
    fn vic3d_xml_bad_files() {
        let one = r#"<calibration><camera id="0">1 2 3 4 5 6 7 8<orientation>0 0 0 0 0 0</orientation></camera></calibration>"#;
        let e = parse_calibration(Path::new("one.xml"), one).expect_err("one camera");
        assert!(e.to_string().contains("one.xml") && e.to_string().contains("2 cameras"));
        let short = r#"<calibration><camera id="0">1 2 3<orientation>0 0 0 0 0 0</orientation></camera></calibration>"#;
        let e = parse_calibration(Path::new("s.xml"), short).expect_err("short");
        assert!(e.to_string().contains("8 numbers"), "{e}");
        assert!(parse_calibration(Path::new("b.xml"), "<calibration><camera").is_err());
        let mut p = sample();
        p.cameras[1].distortion.p1 = 1e-4;
        assert!(to_vic3d_xml(&p).is_err());
    }

    #[test]
    fn opencv_yaml_fixture() {
        let yaml = "%YAML:1.0
---
image_width: 640
image_height: 480
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1000., 0., 319.5, 0., 1010., 239.5, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.1, 0.05, 1.0e-3, -2.0e-3,
       0.01 ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1005., 0., 320.5, 0., 1004., 240.5, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.8660254037844387, 0., -0.5, 0., 1., 0., 0.5, 0., 0.8660254037844387 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -300., 0., 80. ]
rms: 0.061
";
        let p = parse_calibration(Path::new("stereo.yml"), yaml).expect("reads");
        let [l, r] = &p.cameras;
        assert_eq!(l.intrinsics.fx, 1000.0);
        assert_eq!(l.intrinsics.fy, 1010.0);
        assert_eq!(l.intrinsics.cy, 239.5);
        assert_eq!(l.distortion.p1, 1e-3);
        assert_eq!(l.distortion.p2, -2e-3);
        assert_eq!(l.distortion.k3, 0.01);
        assert_eq!(r.intrinsics.cx, 320.5);
        assert_eq!(l.rotation, Matrix3::identity());
        assert_eq!(r.translation_mm, Vector3::new(-300.0, 0.0, 80.0));
        assert_eq!(r.rotation[(0, 2)], -0.5);
        assert_eq!(p.image_size, Some([640, 480]));
        assert_eq!(p.reprojection_error_px, Some(0.061));
        // x_right = R x_left + T: the left camera's centre sits at T in the right frame.
        assert!((r.to_camera(&Vector3::zeros()) - Vector3::new(-300.0, 0.0, 80.0)).norm() < 1e-12);
        let missing = yaml.replace("T:", "X:");
        let e = parse_calibration(Path::new("m.yml"), &missing).expect_err("no T");
        assert!(
            e.to_string().contains("m.yml") && e.to_string().contains("no T"),
            "{e}"
        );
    }

    #[test]
    fn toml_round_trip() {
        let mut p = sample();
        p.cameras[0].distortion.p1 = 3e-4;
        p.reprojection_error_px = Some(0.05);
        let text = to_toml(&p);
        let q = parse_calibration(Path::new("cal.toml"), &text).expect("reads");
        assert_eq!(p, q);
        let px = Point2::new(100.0, 200.0);
        assert_eq!(p.cameras[0].undistort(px), q.cameras[0].undistort(px));
        assert!(parse_calibration(Path::new("x.toml"), "left = 3").is_err());
    }

    /// Two cameras with every number distinct, the right one first in the file: each value
    /// must come from its own camera and its own place.
    #[test]
    fn vic3d_xml_every_field_from_its_camera() {
        let xml = r#"<?xml version="1.0" encoding="ISO-8859-1"?>
<!DOCTYPE vpml>
<project>
 <calibration lri="calibration">
  <camera id="1">2099.25 1398.75 11327.25 11330.5 -0.625 -0.1875 0.09375 -0.046875<orientation>-2.5 26.75 -1.25 337.5 -3.375 515.625</orientation>
  </camera>
  <camera id="0">2101.5 1402.25 11328.5 11329.75 0.375 -0.125 0.0625 -0.03125<orientation>1.5 -27.25 0.75 -338.5 2.125 512.875</orientation>
  </camera>
 </calibration>
 <projectaois lri="projectaois"><aoinode lri="aoinode">
   <polygonmask width="4240" height="2824" lri="polygonmask"/></aoinode></projectaois>
</project>"#;
        let p = parse_calibration(Path::new("cal.xml"), xml).expect("reads");
        let want = [
            (
                [2101.5, 1402.25, 11328.5, 11329.75, 0.375],
                [-0.125, 0.0625, -0.03125],
                [1.5, -27.25, 0.75],
                [-338.5, 2.125, 512.875],
            ),
            (
                [2099.25, 1398.75, 11327.25, 11330.5, -0.625],
                [-0.1875, 0.09375, -0.046875],
                [-2.5, 26.75, -1.25],
                [337.5, -3.375, 515.625],
            ),
        ];
        for (c, (k, d, a, t)) in p.cameras.iter().zip(want) {
            let i = &c.intrinsics;
            assert_eq!([i.cx, i.cy, i.fx, i.fy, i.skew], k);
            let dd = &c.distortion;
            assert_eq!(
                [dd.k1, dd.k2, dd.k3, dd.p1, dd.p2],
                [d[0], d[1], d[2], 0.0, 0.0]
            );
            assert_eq!(c.rotation, rotation_from_cardan_deg(a[0], a[1], a[2]));
            // Degrees, and R(2, 0) = -sin(beta).
            assert!((c.rotation[(2, 0)] + a[1].to_radians().sin()).abs() < 1e-15);
            assert_eq!(c.translation_mm, Vector3::new(t[0], t[1], t[2]));
        }
        assert_eq!(p.image_size, Some([4240, 2824]));
        assert_eq!(p.reprojection_error_px, None);
    }

    /// The numbers of one `<camera id="ID">` element as written: the 8 before
    /// `<orientation>` and the 6 inside it.
    fn written_numbers(xml: &str, id: usize) -> (Vec<f64>, Vec<f64>) {
        let start = xml
            .find(&format!("<camera id=\"{id}\">"))
            .expect("camera element");
        let rest = &xml[start..];
        let rest = &rest[rest.find('>').expect("tag end") + 1..];
        let (own, rest) = rest.split_once("<orientation>").expect("orientation");
        let (orient, _) = rest.split_once("</orientation>").expect("orientation end");
        let parse = |s: &str| -> Vec<f64> {
            s.split_whitespace()
                .map(|t| t.parse().expect("a number"))
                .collect()
        };
        (parse(own), parse(orient))
    }

    #[test]
    fn vic3d_xml_writes_each_number_in_its_place() {
        let mut p = sample();
        let angles = [[10.0, -20.0, 30.0], [-5.0, 15.0, 170.0]];
        let shifts = [[-338.5, 2.125, 512.875], [337.5, -3.375, 515.625]];
        for (i, c) in p.cameras.iter_mut().enumerate() {
            let f = i as f64;
            c.intrinsics = Intrinsics {
                fx: 11328.5 + f,
                fy: 11329.75 + f,
                skew: 0.375 - f,
                cx: 2101.5 + f,
                cy: 1402.25 + f,
            };
            c.distortion = Distortion {
                k1: -0.125 - f,
                k2: 0.0625 + f,
                k3: -0.03125 - f,
                p1: 0.0,
                p2: 0.0,
            };
            let [a, b, g] = angles[i];
            c.rotation = rotation_from_cardan_deg(a, b, g);
            c.translation_mm = Vector3::from(shifts[i]);
        }
        p.image_size = Some([1280, 800]);
        let xml = to_vic3d_xml(&p).expect("writes");
        for (i, c) in p.cameras.iter().enumerate() {
            let (own, orient) = written_numbers(&xml, i);
            let (k, d) = (&c.intrinsics, &c.distortion);
            assert_eq!(own, [k.cx, k.cy, k.fx, k.fy, k.skew, d.k1, d.k2, d.k3]);
            assert_eq!(orient.len(), 6);
            for j in 0..3 {
                assert!((orient[j] - angles[i][j]).abs() < 1e-9, "{orient:?}");
            }
            assert_eq!(orient[3..], shifts[i]);
        }
        assert!(xml.contains("width=\"1280\" height=\"800\""), "{xml}");
    }

    /// A `cv::FileStorage` file with skew, unequal focal lengths, every distortion term and
    /// a rotation that is not its own transpose (R = [0.36 0.48 -0.8; -0.8 0.6 0;
    /// 0.48 0.64 0.6], exact), every number distinct.
    const DISTINCT_YAML: &str = "%YAML:1.0
---
M1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1001.5, 0.25, 319.75, 0., 1009.5, 241.25, 0., 0., 1. ]
D1: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.11, 0.052, 1.3e-3, -2.7e-3, 0.013 ]
M2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1004.5, -0.5, 322.25, 0., 1006.75, 238.5, 0., 0., 1. ]
D2: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.021, -0.043, 4.1e-4, 6.7e-4, -8.9e-3 ]
R: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 0.36, 0.48, -0.8, -0.8, 0.6, 0., 0.48, 0.64, 0.6 ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -337.25, 4.5, 81.75 ]
imageSize: [ 640, 480 ]
";

    #[test]
    fn opencv_yaml_every_field_in_its_place() {
        let p = parse_calibration(Path::new("stereo.yml"), DISTINCT_YAML).expect("reads");
        let [l, r] = &p.cameras;
        let k = |c: &Camera| {
            let i = &c.intrinsics;
            [i.fx, i.fy, i.skew, i.cx, i.cy]
        };
        let d = |c: &Camera| {
            let d = &c.distortion;
            [d.k1, d.k2, d.p1, d.p2, d.k3]
        };
        assert_eq!(k(l), [1001.5, 1009.5, 0.25, 319.75, 241.25]);
        assert_eq!(d(l), [-0.11, 0.052, 1.3e-3, -2.7e-3, 0.013]);
        assert_eq!(k(r), [1004.5, 1006.75, -0.5, 322.25, 238.5]);
        assert_eq!(d(r), [0.021, -0.043, 4.1e-4, 6.7e-4, -8.9e-3]);
        // Row-major data; the left camera is the world.
        let rot = Matrix3::new(0.36, 0.48, -0.8, -0.8, 0.6, 0.0, 0.48, 0.64, 0.6);
        assert_eq!(l.rotation, Matrix3::identity());
        assert_eq!(l.translation_mm, Vector3::zeros());
        assert_eq!(r.rotation, rot);
        assert_eq!(r.translation_mm, Vector3::new(-337.25, 4.5, 81.75));
        // x_right = R x_left + T for a point in the left camera's frame.
        let x = Vector3::new(10.0, -20.0, 600.0);
        assert!((r.to_camera(&x) - (rot * x + Vector3::new(-337.25, 4.5, 81.75))).norm() < 1e-12);
        // cv::Size is written width first.
        assert_eq!(p.image_size, Some([640, 480]));
        assert_eq!(p.reprojection_error_px, None);
        // The other spellings of the keys read the same.
        let renamed = DISTINCT_YAML
            .replace("M1:", "cameraMatrix1:")
            .replace("D1:", "distCoeffs1:")
            .replace("M2:", "K2:")
            .replace("D2:", "distCoeffs2:");
        let q = parse_calibration(Path::new("stereo.yml"), &renamed).expect("reads");
        assert_eq!(p, q);
    }

    #[test]
    fn opencv_yaml_distortion_lengths() {
        // Four coefficients: k3 is 0.
        let four = DISTINCT_YAML.replace(
            "cols: 5\n   dt: d\n   data: [ -0.11, 0.052, 1.3e-3, -2.7e-3, 0.013 ]",
            "cols: 4\n   dt: d\n   data: [ -0.11, 0.052, 1.3e-3, -2.7e-3 ]",
        );
        assert_ne!(four, DISTINCT_YAML);
        let p = parse_calibration(Path::new("s.yml"), &four).expect("reads");
        assert_eq!(p.cameras[0].distortion.k3, 0.0);
        assert_eq!(p.cameras[0].distortion.p2, -2.7e-3);
        // Eight with the rational terms zero: the same as five.
        let eight = DISTINCT_YAML.replace(
            "cols: 5\n   dt: d\n   data: [ 0.021, -0.043, 4.1e-4, 6.7e-4, -8.9e-3 ]",
            "cols: 8\n   dt: d\n   data: [ 0.021, -0.043, 4.1e-4, 6.7e-4, -8.9e-3, 0., 0., 0. ]",
        );
        assert_ne!(eight, DISTINCT_YAML);
        let q = parse_calibration(Path::new("s.yml"), &eight).expect("reads");
        assert_eq!(
            q,
            parse_calibration(Path::new("s.yml"), DISTINCT_YAML).expect("reads")
        );
        // A rational term the model lacks, or too few terms: refused.
        let k4 = eight.replace("-8.9e-3, 0., 0., 0.", "-8.9e-3, 0.2, 0., 0.");
        let e = parse_calibration(Path::new("s.yml"), &k4).expect_err("k4");
        assert!(e.to_string().contains("k4"), "{e}");
        let three = DISTINCT_YAML.replace(
            "cols: 5\n   dt: d\n   data: [ 0.021, -0.043, 4.1e-4, 6.7e-4, -8.9e-3 ]",
            "cols: 3\n   dt: d\n   data: [ 0.021, -0.043, 4.1e-4 ]",
        );
        let e = parse_calibration(Path::new("s.yml"), &three).expect_err("three");
        assert!(e.to_string().contains("at least"), "{e}");
    }

    #[test]
    fn toml_as_written_by_hand() {
        let text = "image_size = [4240, 2824]
reprojection_error_px = 0.064

[left]
rotation = [[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]]
translation_mm = [1.5, -2.5, 600.25]

[left.intrinsics]
fx = 11328.5
fy = 11329.75
skew = 0.375
cx = 2101.5
cy = 1402.25

[left.distortion]
k1 = -0.125
k2 = 0.0625
k3 = -0.03125
p1 = 0.0015
p2 = -0.0025

[right]
rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
translation_mm = [-676.5, 3.25, 7.75]

[right.intrinsics]
fx = 11327.25
fy = 11330.5
cx = 2099.25
cy = 1398.75
";
        let p = parse_calibration(Path::new("cal.toml"), text).expect("reads");
        let [l, r] = &p.cameras;
        assert_eq!(
            l.intrinsics,
            Intrinsics {
                fx: 11328.5,
                fy: 11329.75,
                skew: 0.375,
                cx: 2101.5,
                cy: 1402.25
            }
        );
        assert_eq!(
            l.distortion,
            Distortion {
                k1: -0.125,
                k2: 0.0625,
                k3: -0.03125,
                p1: 0.0015,
                p2: -0.0025
            }
        );
        // The rows as written.
        assert_eq!(
            l.rotation,
            Matrix3::new(0.36, 0.48, -0.8, -0.8, 0.6, 0.0, 0.48, 0.64, 0.6)
        );
        assert_eq!(l.translation_mm, Vector3::new(1.5, -2.5, 600.25));
        // Skew and distortion left out are zero.
        assert_eq!(r.intrinsics.skew, 0.0);
        assert_eq!(r.intrinsics.fy, 11330.5);
        assert_eq!(r.distortion, Distortion::default());
        assert_eq!(r.translation_mm, Vector3::new(-676.5, 3.25, 7.75));
        assert_eq!(p.image_size, Some([4240, 2824]));
        assert_eq!(p.reprojection_error_px, Some(0.064));
        // And written back, the rows are the rows.
        let out = to_toml(&p);
        assert!(
            out.contains("rotation = [[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]]"),
            "{out}"
        );
    }

    #[test]
    fn format_by_content_then_extension() {
        let d = |name: &str, text: &str| detect(Path::new(name), text);
        assert_eq!(
            d("cal.txt", "\u{feff}  <?xml version=\"1.0\"?>"),
            CalibrationFormat::Vic3dXml
        );
        // A project file without a declaration, under another name.
        assert_eq!(d("run.z3d", "<project>"), CalibrationFormat::Vic3dXml);
        assert_eq!(d("cal.toml", "%YAML:1.0\n"), CalibrationFormat::OpenCvYaml);
        assert_eq!(
            d("cal", "M1: !!opencv-matrix\n"),
            CalibrationFormat::OpenCvYaml
        );
        assert_eq!(d("cal.XML", "junk"), CalibrationFormat::Vic3dXml);
        assert_eq!(d("cal.Yaml", "junk"), CalibrationFormat::OpenCvYaml);
        assert_eq!(d("cal.yml", "junk"), CalibrationFormat::OpenCvYaml);
        assert_eq!(d("cal.toml", "[left]"), CalibrationFormat::Toml);
        assert_eq!(d("cal", "[left]"), CalibrationFormat::Toml);
    }

    #[test]
    fn latin1_file_and_invalid_cameras() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("cal.xml");
        let xml = to_vic3d_xml(&sample()).expect("writes");
        // Vic-3D's ISO-8859-1: a project directory named with a u-umlaut (0xFC).
        let mut bytes = xml
            .replace("<project>", "<project dir=\"C:/M\u{1}ller\">")
            .into_bytes();
        let at = bytes.iter().position(|&b| b == 1).expect("marker");
        bytes[at] = 0xfc;
        std::fs::write(&path, &bytes).expect("write");
        let p = read_calibration(&path).expect("reads latin-1");
        same_meaning(&sample(), &p);
        // A focal length of 0 is no camera.
        let mut bad = sample();
        bad.cameras[1].intrinsics.fy = 0.0;
        let xml = to_vic3d_xml(&bad).expect("writes");
        let e = parse_calibration(Path::new("z.xml"), &xml).expect_err("fy = 0");
        assert!(
            e.to_string().contains("z.xml") && e.to_string().contains("focal"),
            "{e}"
        );
    }
}
