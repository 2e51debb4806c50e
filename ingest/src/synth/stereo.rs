//! `stereoct synth --stereo`: the synthetic build as two calibrated cameras record it.
//!
//! The truth surfaces are those of [`super::synth`]; instead of point clouds, each layer
//! gets the left and right images of its unfused and fused surface, rendered by
//! [`stereoct_stereo::render`] through a pinhole pair with lens distortion at the
//! dissertation's geometry (35 mm lenses, f = 11328 px, 600 mm from the bed, 676 mm apart),
//! with the true calibration as a Vic-3D `cal.xml` and a manifest of image patterns.

use std::path::Path;

use nalgebra::{Matrix3, Point2, Vector3};
use serde::Serialize;
use stereoct_stereo::calib_file;
use stereoct_stereo::camera::{Distortion, StereoPair};
use stereoct_stereo::render::{self, HeightGrid, Material, RenderParams, Texture};
use stereoct_stereo::target::TargetSpec;
use stereoct_stereo::target_set::{Pose, TargetSetParams, synth_target_set_with, write_target_set};

use super::{
    IMAGE_MARGIN_MM, LayerRaster, PIXEL_MM, SynthParams, hash, make_layer, manifest_for,
    write_file, write_truth,
};
use crate::error::{IngestError, Result};
use crate::manifest::{Manifest, State};

/// The dissertation's set-up: focal length (px), working distance and baseline (mm).
pub const FOCAL_PX: f64 = 11328.0;
pub const DISTANCE_MM: f64 = 600.0;
pub const BASELINE_MM: f64 = 676.0;

/// How the images are made.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StereoParams {
    /// Image width and height, px; `None`: large enough that both cameras see the whole
    /// region (1795 x 1646 px for the sample's 102 x 76 mm). A smaller sensor sees
    /// the middle of the region.
    pub size: Option<[usize; 2]>,
    /// Bits per pixel: 8, or 12 stored in 16-bit TIFFs.
    pub bits: u8,
    /// The correlation the manifest asks ingest for.
    pub subset_px: u32,
    pub step_px: u32,
    /// Also a calibration-target image set through the same cameras, in [`TARGET_DIR`].
    pub target: bool,
}

impl Default for StereoParams {
    fn default() -> Self {
        StereoParams {
            size: None,
            bits: 8,
            subset_px: 29,
            step_px: 5,
            target: true,
        }
    }
}

/// Where the calibration-target images of a stereo build go, beside `build.toml`.
pub const TARGET_DIR: &str = "calibration";

/// What the calibration-target set of a stereo build holds.
#[derive(Debug, Clone, Serialize)]
pub struct TargetSetSummary {
    pub dir: std::path::PathBuf,
    pub poses: usize,
    pub pitch_mm: f64,
    /// Where the target's origin lies in the build's frame in the first pose, which lies
    /// flat on the bed (Z = 0) with the target's X and Y along the build's: the frame a
    /// calibration from these images is in (Vic-3D's convention) is the build's frame
    /// less this offset.
    pub origin_mm: [f64; 3],
}

/// What `synth --stereo` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct StereoSummary {
    pub dir: std::path::PathBuf,
    pub layers: u32,
    pub image_size: [usize; 2],
    pub bits: u8,
    /// Control points of one pair at the manifest's subset and step.
    pub points_per_pair: usize,
    pub grid: [usize; 2],
    pub calibration: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target: Option<TargetSetSummary>,
}

/// The image patterns (Vic-3D's `_0` left, `_1` right) and the calibration file's name.
const LEFT: &str = "images/{layer:04}-{state}_0.tif";
const RIGHT: &str = "images/{layer:04}-{state}_1.tif";
const CALIBRATION: &str = "cal.xml";

fn pattern(side: &str, state: State) -> String {
    side.replace("{state}", state.name())
}

/// The true cameras: each with its own focal length, principal point and radial distortion
/// (a Vic-3D `cal.xml` holds no tangential terms), both aimed at the middle of `region`
/// on the plane Z = 0 of the build's frame, X along the baseline.
pub fn cameras(region: [f64; 4], size: Option<[usize; 2]>, subset_px: u32) -> Result<StereoPair> {
    let make = |size: [u32; 2]| {
        let mut pair = StereoPair::looking_down(
            FOCAL_PX,
            size,
            DISTANCE_MM,
            BASELINE_MM,
            Distortion {
                k1: -0.2,
                k2: 0.1,
                ..Distortion::default()
            },
        );
        let r = &mut pair.cameras[1];
        r.intrinsics.fx *= 1.003;
        r.intrinsics.fy *= 1.003;
        r.intrinsics.cx += 4.0;
        r.intrinsics.cy -= 3.0;
        r.distortion.k1 = -0.15;
        r.distortion.k2 = 0.05;
        let centre = Vector3::new(
            0.5 * (region[0] + region[1]),
            0.5 * (region[2] + region[3]),
            0.0,
        );
        pair.moved_by(centre)
    };
    let size = match size {
        Some([w, h]) => [w as u32, h as u32],
        None => cover(&make([0, 0]), region, subset_px),
    };
    let pair = make(size);
    // The cameras that render are the ones the file holds, to the file's precision.
    let xml = calib_file::to_vic3d_xml(&pair).map_err(|e| IngestError::Usage(e.to_string()))?;
    calib_file::parse_vic3d_xml(Path::new(CALIBRATION), &xml)
        .map(|mut p| {
            p.image_size = Some(size);
            p
        })
        .map_err(|e| IngestError::Usage(e.to_string()))
}

/// The image size at which both cameras of `pair` (made for size 0 x 0, so pixel offsets
/// from the principal point are what count) see all of `region` plus a margin that keeps
/// the border's control points' subsets inside the image.
fn cover(pair: &StereoPair, region: [f64; 4], subset_px: u32) -> [u32; 2] {
    let m = IMAGE_MARGIN_MM;
    let [x0, x1, y0, y1] = [region[0] - m, region[1] + m, region[2] - m, region[3] + m];
    let (mut du, mut dv): (f64, f64) = (0.0, 0.0);
    for cam in &pair.cameras {
        let c = Point2::new(cam.intrinsics.cx, cam.intrinsics.cy);
        for k in 0..=32 {
            let t = k as f64 / 32.0;
            for p in [
                [x0 + t * (x1 - x0), y0],
                [x0 + t * (x1 - x0), y1],
                [x0, y0 + t * (y1 - y0)],
                [x1, y0 + t * (y1 - y0)],
            ] {
                if let Some(px) = cam.project(&Vector3::new(p[0], p[1], 0.0)) {
                    du = du.max((px.x - c.x).abs());
                    dv = dv.max((px.y - c.y).abs());
                }
            }
        }
    }
    let pad = subset_px as f64 / 2.0 + 2.0;
    [
        (2.0 * (du + pad)).ceil() as u32,
        (2.0 * (dv + pad)).ceil() as u32,
    ]
}

impl TargetSetSummary {
    /// A calibration from this set's images, which is in the target's frame of the first
    /// pose, moved into the build's frame.
    pub fn to_build_frame(&self, calibrated: &StereoPair) -> StereoPair {
        calibrated.moved_by(Vector3::from(self.origin_mm))
    }
}

/// A dot grid for the build's cameras: 10 x 14 dots over about 60 % of the field's width,
/// the pitch rounded to 0.1 mm.
fn target_spec(size: [usize; 2]) -> TargetSpec {
    let field_mm = size[0] as f64 * DISTANCE_MM / FOCAL_PX;
    let pitch_mm = (0.6 * field_mm / 13.0 * 10.0).round().max(1.0) / 10.0;
    TargetSpec {
        pitch_mm,
        dot_diameter_mm: Some(pitch_mm / 2.0),
        marker_diameter_mm: Some(0.75 * pitch_mm),
        ..TargetSpec::standard_dot_grid()
    }
}

/// Renders the calibration-target set through `pair` (the build's cameras, aimed at
/// `centre` on Z = 0) into `dir`: the standard poses about `centre`, the first replaced by
/// the target lying flat on the bed with its middle at `centre`.
fn write_target(
    dir: &Path,
    pair: &StereoPair,
    size: [usize; 2],
    centre: Vector3<f64>,
    seed: u64,
) -> Result<TargetSetSummary> {
    let spec = target_spec(size);
    let mut p = TargetSetParams::standard(spec.clone());
    p.size = size;
    p.focal_px = FOCAL_PX;
    p.distance_mm = DISTANCE_MM;
    p.baseline_mm = BASELINE_MM;
    p.seed = seed;
    // Edges are anti-aliased analytically; 2 x 2 samples keep a full sensor's set quick.
    p.render.supersample = 2;
    let [nr, nc] = spec.feature_dims();
    let middle = spec.xy_of((nr as f64 - 1.0) / 2.0, (nc as f64 - 1.0) / 2.0);
    let mut poses: Vec<Pose> = p
        .poses()
        .into_iter()
        .map(|q| Pose {
            rotation: q.rotation,
            translation_mm: q.translation_mm + centre,
        })
        .collect();
    let origin = centre - Vector3::new(middle.x, middle.y, 0.0);
    poses[0] = Pose {
        rotation: Matrix3::identity(),
        translation_mm: origin,
    };
    let stereo_err = |e: stereoct_stereo::StereoError| IngestError::Usage(e.to_string());
    let set = synth_target_set_with(&p, pair, poses).map_err(stereo_err)?;
    write_target_set(dir, &set, &spec, p.render.bits).map_err(|e| match e {
        stereoct_stereo::StereoError::Io { path, source } => IngestError::io(path, source),
        e => stereo_err(e),
    })?;
    Ok(TargetSetSummary {
        dir: dir.to_path_buf(),
        poses: p.views,
        pitch_mm: spec.pitch_mm,
        origin_mm: [origin.x, origin.y, origin.z],
    })
}

/// A surface of the layer's raster as the height field the renderer casts rays onto (the
/// same bilinear interpolant the truth maps sample).
fn height_grid(raster: &LayerRaster, field: &[f32]) -> HeightGrid {
    let o = LayerRaster::x_mm(0);
    HeightGrid {
        origin_mm: [o, o],
        spacing_mm: PIXEL_MM,
        nx: raster.nx,
        ny: raster.ny,
        z_mm: field.iter().map(|&z| z as f64).collect(),
    }
}

/// What each place of the bed looks like. Powder: the particles (15-45 um) are smaller than
/// a pixel (53 um), so what the lenses resolve is a random field of particle clusters
/// about 3 px across, dark between them, of high contrast. Fused tracks: smoother (features
/// of about 6 px), brighter (specular metal) and of under half the powder's contrast; the
/// two stay apart in grey level even in the vignetted corners, so a fixed threshold of the
/// left image (128 of 255) tells them apart.
fn materials(seed: u64, layer: u32) -> [Material; 2] {
    let mm_per_px = DISTANCE_MM / FOCAL_PX;
    let powder = Material {
        texture: Texture::speckle(hash(&[seed, 111, layer as u64]), mm_per_px),
        background: 0.05,
        contrast: 0.4,
    };
    let fused = Material {
        texture: Texture {
            seed: hash(&[seed, 112, layer as u64]),
            cell_mm: 6.0 * mm_per_px,
            sigma_mm: 2.5 * mm_per_px,
        },
        background: 0.7,
        contrast: 0.15,
    };
    [powder, fused]
}

/// The manifest of a stereo build: the usual one with image patterns and the calibration.
pub fn manifest_for_stereo(params: &SynthParams, sp: &StereoParams) -> Manifest {
    let mut m = manifest_for(params);
    let f = &mut m.files;
    f.unfused.clear();
    f.fused.clear();
    f.unfused_left = Some(pattern(LEFT, State::Unfused));
    f.unfused_right = Some(pattern(RIGHT, State::Unfused));
    f.fused_left = Some(pattern(LEFT, State::Fused));
    f.fused_right = Some(pattern(RIGHT, State::Fused));
    // The left image of the fused surface registers the geometry; the registration reads
    // 8-bit images, so a 12-bit build takes the true mask instead.
    f.image = (sp.bits == 8).then(|| pattern(LEFT, State::Fused));
    f.image_threshold = (sp.bits == 8).then_some(128.0);
    f.mask = (sp.bits != 8).then(|| "truth/{layer:04}-mask.tif".to_string());
    let c = &mut m.calibration;
    c.file = Some(CALIBRATION.into());
    c.baseline_mm = BASELINE_MM;
    c.focal_length_px = FOCAL_PX;
    c.working_distance_mm = DISTANCE_MM;
    c.subset_px = Some(sp.subset_px);
    c.step_px = Some(sp.step_px);
    m
}

/// Writes a synthetic build of stereo images into `out`. `tick` is called once a layer.
pub fn synth_stereo(
    out: &Path,
    params: &SynthParams,
    sp: &StereoParams,
    tick: &(dyn Fn() + Sync),
) -> Result<StereoSummary> {
    if !(sp.bits == 8 || sp.bits == 12) {
        return Err(IngestError::Usage(format!(
            "--bits must be 8 or 12, got {}",
            sp.bits
        )));
    }
    if let Some([w, h]) = sp.size
        && (w < 64 || h < 64 || w > 10_000 || h > 10_000)
    {
        return Err(IngestError::Usage(format!(
            "--stereo-size {w}x{h}: each side must be 64 to 10000 px"
        )));
    }
    let manifest = manifest_for_stereo(params, sp);
    if let Err(e) = manifest.correlate_params().check() {
        return Err(IngestError::Usage(e.to_string()));
    }
    let world = super::start(out, params, &manifest)?;
    let pair = cameras(world.region, sp.size, sp.subset_px)?;
    let size = pair
        .image_size
        .map_or([0, 0], |[w, h]| [w as usize, h as usize]);
    let xml = calib_file::to_vic3d_xml(&pair).map_err(|e| IngestError::Usage(e.to_string()))?;
    write_file(&out.join(CALIBRATION), xml.as_bytes())?;
    let grid = manifest.grid();
    let seed = params.seed;
    for layer in 1..=params.layers {
        let raster = make_layer(&world, layer);
        write_truth(out, &grid, &raster, layer)?;
        let [powder, fused] = materials(seed, layer);
        for (state, field) in [
            (State::Unfused, &raster.unfused),
            (State::Fused, &raster.fused),
        ] {
            let surface = height_grid(&raster, field);
            let look = |x: f64, y: f64| {
                if state == State::Fused && raster.mask_at(x, y) {
                    fused
                } else {
                    powder
                }
            };
            let rp = RenderParams {
                supersample: 2,
                bits: sp.bits,
                vignetting: 0.2,
                noise: 0.004,
                noise_seed: hash(&[seed, 113, layer as u64, state as u64]),
                ..RenderParams::speckle(seed, DISTANCE_MM / FOCAL_PX)
            };
            let images = render::render_pair_with(&pair, size, &surface, &look, &rp)
                .map_err(|e| IngestError::Usage(e.to_string()))?;
            for (img, side) in images.iter().zip([LEFT, RIGHT]) {
                let path = Manifest::layer_path(out, &pattern(side, state), layer);
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
                }
                render::write_tiff(&path, img, sp.bits)
                    .map_err(|e| IngestError::format(&path, e.to_string()))?;
            }
        }
        tick();
    }
    let target = if sp.target {
        let [x0, x1, y0, y1] = world.region;
        let centre = Vector3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
        Some(write_target(
            &out.join(TARGET_DIR),
            &pair,
            size,
            centre,
            hash(&[seed, 114]),
        )?)
    } else {
        None
    };
    let lattice = |len: usize| {
        let half = sp.subset_px as usize / 2;
        let step = sp.step_px as usize;
        let first = half.div_ceil(step) * step;
        (len - 1 - half).saturating_sub(first) / step + 1
    };
    Ok(StereoSummary {
        dir: out.to_path_buf(),
        layers: params.layers,
        image_size: size,
        bits: sp.bits,
        points_per_pair: lattice(size[0]) * lattice(size[1]),
        grid: [grid.nx, grid.ny],
        calibration: CALIBRATION.into(),
        target,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_sensor_sees_the_whole_region_in_both_cameras() {
        let region = [0.0, 102.0, 0.0, 76.0];
        let pair = cameras(region, None, 29).expect("cameras");
        let [w, h] = pair.image_size.expect("sized");
        assert!(
            (1600..2000).contains(&w) && (1450..1850).contains(&h),
            "{w} x {h}"
        );
        for cam in &pair.cameras {
            for p in [[0.0, 0.0], [102.0, 0.0], [0.0, 76.0], [102.0, 76.0]] {
                let px = cam
                    .project(&Vector3::new(p[0], p[1], 0.0))
                    .expect("in front");
                let inside = px.x > 14.0 && px.y > 14.0;
                assert!(
                    inside && px.x < w as f64 - 15.0 && px.y < h as f64 - 15.0,
                    "{px}"
                );
            }
            // Aimed at the middle of the region.
            let mid = cam
                .project(&Vector3::new(51.0, 38.0, 0.0))
                .expect("in front");
            assert!(
                (mid.x - cam.intrinsics.cx).abs() < 1.0 && (mid.y - cam.intrinsics.cy).abs() < 1.0
            );
        }
        assert!((pair.baseline_mm() - BASELINE_MM).abs() < 1e-3);
    }
}
