//! Stereo z-height measurement uncertainty (dissertation chapters 2 and 3) and the two
//! numerical checks the dissertation rests it on.
//!
//! # The closed form
//!
//! `Z_error = Z^2 (min_dD + eps) / (B f)`: `Z` the working distance, `B` the baseline, `f`
//! the focal length in pixels, `min_dD` the sub-pixel interpolation error of the correlation
//! (1/16 px, quoted as 0.063 px) and `eps` the calibration reprojection error. In sensor units
//! (Table 3.1) `w_z = (w_i + w_eps) s_p Z^2 / (B f_mm)`, which is the same number once
//! `f_px = f_mm / s_p`. A build variance metric is the difference of two maps, so its
//! worst-case uncertainty is `2 Z_error`; powder and fused layer thickness also carry the
//! platform's `0.2 %` positioning accuracy.
//!
//! | set-up            | Z   | B   | f        | min_dD | eps   | Z_error   |
//! |-------------------|-----|-----|----------|--------|-------|-----------|
//! | 115 mm (T. 2.1)   | 600 | 687 | 51521 px | 0.063  | 0.073 | +-1.4 um  |
//! | 35 mm (T. 2.1)    | 600 | 676 | 11328 px | 0.063  | 0.064 | +-6.0 um  |
//! | 35 mm (T. 3.1)    | 600 | 676 | 35 mm at 3.1 um | 0.063 | 0.064 | +-6.0 um |
//!
//! # The checks ([`simulate_spatial_convolution`], [`simulate_platform_drop`])
//!
//! * Appendix C: a 1-D powder surface with fused steps, reconstructed the way subset
//!   correlation smooths it (a Gaussian window of 55 px sampled every 5 px).
//! * Appendix A / figure 2.8: known platform drops of 0, 30 and 60 um measured as the
//!   difference of two maps, every point inside the closed-form bounds.
//!
//! Both are deterministic for a seed.

use serde::{Deserialize, Serialize};

use crate::manifest::Calibration;
use crate::surface::grid::Map2;

/// The sub-pixel interpolation error the dissertation assumes: 1/16 px, quoted as 0.063 px.
pub const DEFAULT_INTERPOLATION_ERROR_PX: f64 = 0.063;

/// Positioning accuracy of the build platform, as a fraction of the drop (ProX 320: 0.2 %).
pub const PLATFORM_ACCURACY_FRACTION: f64 = 0.002;

/// Height maps behind one build variance metric (T, D and F each difference two maps).
pub const MAPS_PER_METRIC: u32 = 2;

/// A stereo input that is not a positive finite number; `field` names it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} must be a positive number, got {value}")]
pub struct InvalidInput {
    pub field: &'static str,
    pub value: f64,
}

fn positive(field: &'static str, value: f64) -> Result<(), InvalidInput> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(InvalidInput { field, value })
    }
}

/// Focal length in pixels of a lens of `focal_mm` on a sensor of `pixel_um` pixels
/// (`f_px = f_mm / s_p`; 35 mm at 3.1 um gives 11290 px).
pub fn focal_length_px(focal_mm: f64, pixel_um: f64) -> f64 {
    focal_mm / (pixel_um / 1000.0)
}

/// Pointwise z uncertainty in um: `Z^2 (interp + reproj) / (B f)`, lengths in mm, `f` and
/// both errors in pixels.
pub fn z_error_um(
    distance_mm: f64,
    baseline_mm: f64,
    focal_px: f64,
    interpolation_px: f64,
    reprojection_px: f64,
) -> f64 {
    distance_mm * distance_mm * (interpolation_px + reprojection_px) / (baseline_mm * focal_px)
        * 1000.0
}

/// The same in sensor units (Table 3.1): `w_z = (w_i + w_eps) s_p Z^2 / (B f)` with `f` in
/// mm and the pixel size `s_p` in um; in um.
pub fn z_error_sensor_um(
    distance_mm: f64,
    baseline_mm: f64,
    focal_mm: f64,
    pixel_um: f64,
    interpolation_px: f64,
    reprojection_px: f64,
) -> f64 {
    let w_zd_mm = (interpolation_px + reprojection_px) * pixel_um / 1000.0;
    w_zd_mm * distance_mm * distance_mm / (baseline_mm * focal_mm) * 1000.0
}

/// Worst-case uncertainty of a quantity computed from `maps` height maps: the pointwise
/// errors add (`maps * z_error`).
pub fn metric_error_um(z_error_um: f64, maps: u32) -> f64 {
    maps as f64 * z_error_um
}

/// The platform's share of a thickness uncertainty: 0.2 % of the drop (0.12 um at 60 um).
pub fn platform_error_um(drop_um: f64) -> f64 {
    PLATFORM_ACCURACY_FRACTION * drop_um.abs()
}

/// The stereo set-up the closed form needs, in mm and pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StereoSetup {
    /// Z: camera to measurement plane.
    pub working_distance_mm: f64,
    /// B.
    pub baseline_mm: f64,
    /// f, in pixels.
    pub focal_length_px: f64,
    /// eps.
    pub reprojection_error_px: f64,
    /// min_dD.
    pub interpolation_error_px: f64,
}

impl StereoSetup {
    /// Table 2.1, 115 mm lenses (with extension tubes): +-1.4 um.
    pub const TABLE_2_1_115MM: StereoSetup = StereoSetup {
        working_distance_mm: 600.0,
        baseline_mm: 687.0,
        focal_length_px: 51521.0,
        reprojection_error_px: 0.073,
        interpolation_error_px: DEFAULT_INTERPOLATION_ERROR_PX,
    };

    /// Table 2.1, 35 mm lenses: +-6.0 um.
    pub const TABLE_2_1_35MM: StereoSetup = StereoSetup {
        working_distance_mm: 600.0,
        baseline_mm: 676.0,
        focal_length_px: 11328.0,
        reprojection_error_px: 0.064,
        interpolation_error_px: DEFAULT_INTERPOLATION_ERROR_PX,
    };

    /// The set-up a manifest's calibration describes.
    pub fn from_calibration(c: &Calibration) -> StereoSetup {
        StereoSetup {
            working_distance_mm: c.working_distance_mm,
            baseline_mm: c.baseline_mm,
            focal_length_px: c.focal_length_px,
            reprojection_error_px: c.reprojection_error_px,
            interpolation_error_px: c.interpolation_error_px,
        }
    }

    /// Every input must be a positive finite number; the error names the first that is not.
    pub fn validate(&self) -> Result<(), InvalidInput> {
        positive("working_distance_mm", self.working_distance_mm)?;
        positive("baseline_mm", self.baseline_mm)?;
        positive("focal_length_px", self.focal_length_px)?;
        positive("reprojection_error_px", self.reprojection_error_px)?;
        positive("interpolation_error_px", self.interpolation_error_px)
    }

    /// Pointwise z uncertainty at the set-up's working distance, um.
    pub fn z_error_um(&self) -> f64 {
        self.z_error_at_um(self.working_distance_mm)
    }

    /// Pointwise z uncertainty if the working distance were `distance_mm`, um.
    pub fn z_error_at_um(&self, distance_mm: f64) -> f64 {
        z_error_um(
            distance_mm,
            self.baseline_mm,
            self.focal_length_px,
            self.interpolation_error_px,
            self.reprojection_error_px,
        )
    }

    /// Sensitivity of the pointwise uncertainty to the working distance (figure 2.6):
    /// `d Z_error / d Z = 2 Z (min_dD + eps) / (B f)`, in um per mm.
    pub fn z_error_sensitivity_um_per_mm(&self) -> f64 {
        2.0 * self.working_distance_mm * (self.interpolation_error_px + self.reprojection_error_px)
            / (self.baseline_mm * self.focal_length_px)
            * 1000.0
    }

    /// How much the quoted uncertainty moves if the working distance was mismeasured by
    /// `error_mm` (the true distance is `Z + error_mm`), um. Exact, not linearised.
    pub fn z_error_shift_um(&self, error_mm: f64) -> f64 {
        self.z_error_at_um(self.working_distance_mm + error_mm) - self.z_error_um()
    }
}

/// The uncertainties of one set-up.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Uncertainty {
    /// Pointwise z-height uncertainty of one map.
    pub z_error_um: f64,
    /// Worst case of a metric from two maps (`2 z_error_um`).
    pub metric_error_um: f64,
    /// `0.2 %` of the platform drop; `None` when the drop is not known.
    pub platform_error_um: Option<f64>,
    /// `metric_error_um + platform_error_um`; `None` when the drop is not known.
    pub metric_error_with_platform_um: Option<f64>,
    /// `d z_error / d Z`, um per mm of working distance.
    pub z_error_sensitivity_um_per_mm: f64,
}

impl Uncertainty {
    /// The uncertainties of `setup`, with the platform term when the drop is known.
    pub fn new(setup: &StereoSetup, platform_drop_um: Option<f64>) -> Uncertainty {
        let z = setup.z_error_um();
        let metric = metric_error_um(z, MAPS_PER_METRIC);
        let platform = platform_drop_um.map(platform_error_um);
        Uncertainty {
            z_error_um: z,
            metric_error_um: metric,
            platform_error_um: platform,
            metric_error_with_platform_um: platform.map(|p| metric + p),
            z_error_sensitivity_um_per_mm: setup.z_error_sensitivity_um_per_mm(),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// A small seeded generator (splitmix64): reproducible without a dependency.

/// Deterministic pseudo-random numbers for the simulations.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> SplitMix64 {
        SplitMix64(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` (53 random bits), like MATLAB's `rand`.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]: the log stays finite
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Standard normal truncated to `[-k, k]` (rejection), for `k > 0`.
    pub fn truncated_normal(&mut self, k: f64) -> f64 {
        loop {
            let z = self.normal();
            if z.abs() <= k {
                return z;
            }
        }
    }
}

/// Standard deviation of a standard normal truncated to `[-k, k]` (Simpson's rule on
/// `z^2 phi(z)` and `phi(z)`; 1 for a `k` that is not positive and finite).
pub fn truncated_normal_std(k: f64) -> f64 {
    if !(k.is_finite() && k > 0.0) {
        return 1.0;
    }
    let n = 2000usize;
    let h = 2.0 * k / n as f64;
    let (mut m0, mut m2) = (0.0, 0.0);
    for i in 0..=n {
        let z = -k + i as f64 * h;
        let w = if i == 0 || i == n {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        let phi = (-0.5 * z * z).exp();
        m0 += w * phi;
        m2 += w * z * z * phi;
    }
    (m2 / m0).sqrt()
}

// ---------------------------------------------------------------------------------------------
// Appendix C: spatial convolution of a 1-D powder surface

/// A fused region of the appendix C surface: samples `start..=end` set to the step depth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// A-D as in figure 3.13.
    pub label: char,
    /// Nominal width in pixels as the text quotes it (50, 25, 10, 5).
    pub width_px: usize,
    /// First and last sample, 0-based, inclusive.
    pub start: usize,
    pub end: usize,
}

/// The appendix's steps. Its loops `for i = 252:302` etc. are 1-based and inclusive, so each
/// region is one sample wider than its quoted width (51, 26, 11, 6 samples); kept as written.
pub const APPENDIX_C_STEPS: [Step; 4] = [
    Step {
        label: 'A',
        width_px: 50,
        start: 251,
        end: 301,
    },
    Step {
        label: 'B',
        width_px: 25,
        start: 801,
        end: 826,
    },
    Step {
        label: 'C',
        width_px: 10,
        start: 1351,
        end: 1361,
    },
    Step {
        label: 'D',
        width_px: 5,
        start: 1851,
        end: 1856,
    },
];

/// The parameters of the appendix C simulation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConvolutionParams {
    /// Samples in the surface (`x = 0:2125`, 2126 samples).
    pub samples: usize,
    /// Particle-scale texture: uniform in `[0, amplitude)` with its mean removed, mm (0.045).
    pub amplitude_mm: f64,
    /// Height of the fused regions, mm (-0.100).
    pub step_height_mm: f64,
    pub steps: Vec<Step>,
    /// Window length in samples (the 55-px subset).
    pub subset_px: usize,
    /// Standard deviation of the Gaussian window, in samples (see [`gaussian_window`]).
    pub sigma_px: f64,
    /// Sample spacing of the reconstruction (the 5-px step).
    pub spacing_px: usize,
    pub seed: u64,
}

impl Default for ConvolutionParams {
    /// Appendix C as written.
    fn default() -> Self {
        ConvolutionParams {
            samples: 2126,
            amplitude_mm: 0.045,
            step_height_mm: -0.100,
            steps: APPENDIX_C_STEPS.to_vec(),
            subset_px: 55,
            sigma_px: 1.0,
            spacing_px: 5,
            seed: 2126,
        }
    }
}

/// The simulated surface and its reconstruction.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvolutionSim {
    /// The simulated surface, mm, one value a pixel.
    pub surface_mm: Vec<f64>,
    /// Mean of the surface outside the fused regions (about 0: the texture's mean was
    /// removed before the steps replaced it), mm.
    pub powder_level_mm: f64,
    /// Centres of the reconstruction windows (0-based pixels).
    pub sample_px: Vec<usize>,
    /// Reconstructed height at each centre, mm.
    pub reconstructed_mm: Vec<f64>,
    pub steps: Vec<Step>,
}

/// The appendix's window: `normpdf(-h:h)` with `h = floor(subset / 2)`, i.e. a Gaussian of
/// standard deviation `sigma_px` samples over `subset_px` samples, scaled to sum to 1.
///
/// Appendix C calls `normpdf(subset)` with `subset = -27:27` and no sigma, so sigma is
/// 1 px: a 55-sample window whose weight sits within about +-3 px of the centre. That window
/// is not degenerate: its weights already sum to 1 within 1e-8, so the appendix's plain
/// `dot` is a normalised weighted mean, and the scaling here changes nothing measurable.
/// It is implemented as written (the default `sigma_px = 1`) because it is what produced
/// figure 3.13 and the findings the text draws from it: 50- and 25-px steps intact, the
/// 10-px step at full depth narrowed to a point, the 5-px step under-predicted. A Gaussian
/// spread over the whole subset (sigma about 55/6 px) would flatten the 10-px step to about
/// half its depth, contradicting the text; pass a larger `sigma_px` to study that case.
pub fn gaussian_window(subset_px: usize, sigma_px: f64) -> Vec<f64> {
    let half = (subset_px / 2) as i64;
    let sigma = if sigma_px.is_finite() && sigma_px > 0.0 {
        sigma_px
    } else {
        1.0
    };
    let w: Vec<f64> = (-half..=half)
        .map(|k| {
            let z = k as f64 / sigma;
            (-0.5 * z * z).exp() / (sigma * (std::f64::consts::TAU).sqrt())
        })
        .collect();
    let sum: f64 = w.iter().sum();
    if sum > 0.0 {
        w.into_iter().map(|v| v / sum).collect()
    } else {
        w
    }
}

/// The simulated 1-D surface: uniform texture in `[0, amplitude)`, mean removed, then the
/// fused regions set to `step_height_mm` (the appendix replaces the texture there).
pub fn simulated_surface(p: &ConvolutionParams) -> Vec<f64> {
    let mut rng = SplitMix64::new(p.seed);
    let mut z: Vec<f64> = (0..p.samples)
        .map(|_| p.amplitude_mm * rng.uniform())
        .collect();
    let mean = z.iter().sum::<f64>() / z.len().max(1) as f64;
    for v in &mut z {
        *v -= mean;
    }
    for s in &p.steps {
        for v in z.iter_mut().take(s.end + 1).skip(s.start) {
            *v = p.step_height_mm;
        }
    }
    z
}

/// Reconstructs `surface` as subset correlation does: the window's weighted mean at centres
/// `h, h + spacing, ...` while the window fits (the appendix's
/// `for i = subHW+1:spacing:length(x)-subHW-1`, 0-based here).
pub fn reconstruct(surface: &[f64], window: &[f64], spacing_px: usize) -> (Vec<usize>, Vec<f64>) {
    let half = window.len() / 2;
    let step = spacing_px.max(1);
    let mut centres = Vec::new();
    let mut values = Vec::new();
    let mut i = half;
    // 1-based `i <= length(x) - subHW - 1` is 0-based `i + half + 1 < len`: the appendix
    // leaves the last centre that would fit unused, and so does this.
    while i + half + 1 < surface.len() {
        let v: f64 = surface[i - half..=i + half]
            .iter()
            .zip(window)
            .map(|(a, b)| a * b)
            .sum();
        centres.push(i);
        values.push(v);
        i += step;
    }
    (centres, values)
}

/// Runs the appendix C simulation.
pub fn simulate_spatial_convolution(p: &ConvolutionParams) -> ConvolutionSim {
    let surface = simulated_surface(p);
    let window = gaussian_window(p.subset_px, p.sigma_px);
    let (sample_px, reconstructed_mm) = reconstruct(&surface, &window, p.spacing_px);
    let in_step = |i: usize| p.steps.iter().any(|s| (s.start..=s.end).contains(&i));
    let powder: Vec<f64> = surface
        .iter()
        .enumerate()
        .filter(|(i, _)| !in_step(*i))
        .map(|(_, v)| *v)
        .collect();
    let powder_level_mm = powder.iter().sum::<f64>() / powder.len().max(1) as f64;
    ConvolutionSim {
        surface_mm: surface,
        powder_level_mm,
        sample_px,
        reconstructed_mm,
        steps: p.steps.clone(),
    }
}

impl ConvolutionSim {
    /// Depth of a step as reconstructed: the powder level minus the deepest reconstructed
    /// sample whose window centre lies on the step (the nearest sample when none does), um.
    /// Positive for a depression.
    pub fn reconstructed_depth_um(&self, step: &Step) -> f64 {
        let on: Vec<f64> = self
            .sample_px
            .iter()
            .zip(&self.reconstructed_mm)
            .filter(|(c, _)| (step.start..=step.end).contains(*c))
            .map(|(_, v)| *v)
            .collect();
        let deepest = if on.is_empty() {
            let mid = (step.start + step.end) / 2;
            self.sample_px
                .iter()
                .zip(&self.reconstructed_mm)
                .min_by_key(|(c, _)| c.abs_diff(mid))
                .map_or(f64::NAN, |(_, v)| *v)
        } else {
            on.into_iter().fold(f64::INFINITY, f64::min)
        };
        (self.powder_level_mm - deepest) * 1000.0
    }

    /// Depth of a step in the simulated surface itself, um.
    pub fn true_depth_um(&self, step: &Step) -> f64 {
        let v = self.surface_mm.get(step.start).copied().unwrap_or(f64::NAN);
        (self.powder_level_mm - v) * 1000.0
    }

    /// Reconstructed over true depth (1 = depth kept).
    pub fn depth_kept(&self, step: &Step) -> f64 {
        self.reconstructed_depth_um(step) / self.true_depth_um(step)
    }
}

// ---------------------------------------------------------------------------------------------
// Appendix A / figure 2.8: the platform-drop experiment

/// One platform position of the experiment and what the dissertation measured there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DropSpec {
    /// Nominal drop below the reference position, um.
    pub drop_um: f64,
    /// Mean and standard deviation of the measured drop over all points, um.
    pub measured_mean_um: f64,
    pub measured_std_um: f64,
}

/// The three positions of figure 2.8.
pub const FIGURE_2_8_DROPS: [DropSpec; 3] = [
    DropSpec {
        drop_um: 0.0,
        measured_mean_um: -0.09,
        measured_std_um: 0.33,
    },
    DropSpec {
        drop_um: 30.0,
        measured_mean_um: 29.81,
        measured_std_um: 0.56,
    },
    DropSpec {
        drop_um: 60.0,
        measured_mean_um: 59.46,
        measured_std_um: 0.72,
    },
];

/// The parameters of a synthetic platform-drop experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlatformDropParams {
    /// Set-up whose bounds the data is checked against (figure 2.8: Table 2.1's 115 mm).
    pub setup: StereoSetup,
    /// Measurement points as an `nx x ny` map (114 x 78 = 8,892, the figure's count).
    pub nx: usize,
    pub ny: usize,
    pub drops: Vec<DropSpec>,
    /// Point noise is normal truncated at this many (pre-truncation) standard deviations.
    pub truncate_sigma: f64,
    pub seed: u64,
}

impl Default for PlatformDropParams {
    fn default() -> Self {
        PlatformDropParams {
            setup: StereoSetup::TABLE_2_1_115MM,
            nx: 114,
            ny: 78,
            drops: FIGURE_2_8_DROPS.to_vec(),
            truncate_sigma: 2.0,
            seed: 8892,
        }
    }
}

/// The experiment's height maps, mm, on one `nx x ny` grid of points.
#[derive(Debug, Clone, PartialEq)]
pub struct PlatformDropExperiment {
    /// The powder surface itself (unknown to the measurement).
    pub surface: Map2,
    /// The measured reference surface at the nominal platform position.
    pub reference: Map2,
    /// The measured surface after each drop (`drops[k]`), including the 0-um repeat.
    pub measured: Vec<Map2>,
    pub drops: Vec<DropSpec>,
}

/// Noise split of the experiment: the reference map's point noise and each dropped map's,
/// standard deviations in um after truncation.
fn noise_split(drops: &[DropSpec]) -> (f64, Vec<f64>) {
    // The 0-um repeat is two equally noisy maps: each carries 1/sqrt(2) of its spread.
    let repeat = drops
        .iter()
        .find(|d| d.drop_um == 0.0)
        .or(drops.first())
        .map_or(0.0, |d| d.measured_std_um);
    let reference = repeat / std::f64::consts::SQRT_2;
    let per_drop = drops
        .iter()
        .map(|d| {
            (d.measured_std_um.powi(2) - reference.powi(2))
                .max(0.0)
                .sqrt()
        })
        .collect();
    (reference, per_drop)
}

/// Generates the experiment: a powder surface; a reference measurement of it; and for each
/// drop a measurement of the surface lowered by the drop. Each measurement adds point noise
/// (normal, truncated at `truncate_sigma`) and the dropped ones a uniform offset, chosen so
/// that the recovered drops (reference minus dropped map) have the figure's means and
/// standard deviations.
pub fn simulate_platform_drop(p: &PlatformDropParams) -> PlatformDropExperiment {
    let mut rng = SplitMix64::new(p.seed);
    let (nx, ny) = (p.nx, p.ny);
    // Broad hills of +-30 um plus +-22.5 um particle texture, in mm.
    let mut surface = Map2::filled(nx, ny, 0.0);
    let (ax, ay) = (rng.uniform() * 6.0, rng.uniform() * 6.0);
    for j in 0..ny {
        for i in 0..nx {
            let (x, y) = (i as f64 / nx.max(1) as f64, j as f64 / ny.max(1) as f64);
            let hills = 0.018 * (std::f64::consts::TAU * (1.3 * x) + ax).sin()
                + 0.012 * (std::f64::consts::TAU * (0.8 * y + 0.4 * x) + ay).cos();
            let texture = 0.045 * (rng.uniform() - 0.5);
            surface.set(i, j, (hills + texture) as f32);
        }
    }
    let k = p.truncate_sigma;
    let spread = truncated_normal_std(k);
    let (ref_std_um, drop_std_um) = noise_split(&p.drops);
    let mut noisy = |base: &Map2, offset_um: f64, std_um: f64| {
        let scale = std_um / spread;
        Map2 {
            nx: base.nx,
            ny: base.ny,
            data: base
                .data
                .iter()
                .map(|&v| {
                    let e_um = offset_um + scale * rng.truncated_normal(k);
                    (v as f64 + e_um / 1000.0) as f32
                })
                .collect(),
        }
    };
    let reference = noisy(&surface, 0.0, ref_std_um);
    let measured = p
        .drops
        .iter()
        .zip(&drop_std_um)
        .map(|(d, &std_um)| {
            // Recovered = reference - measured = drop - offset (+ noise): the offset makes
            // the recovered mean the figure's.
            let offset_um = d.drop_um - d.measured_mean_um;
            let lowered = Map2 {
                nx,
                ny,
                data: surface
                    .data
                    .iter()
                    .map(|&v| (v as f64 - d.drop_um / 1000.0) as f32)
                    .collect(),
            };
            noisy(&lowered, offset_um, std_um)
        })
        .collect();
    PlatformDropExperiment {
        surface,
        reference,
        measured,
        drops: p.drops.clone(),
    }
}

/// The drop at every point as the difference of two measured maps, `reference - dropped`, um.
pub fn recover_drop_um(reference: &Map2, dropped: &Map2) -> Vec<f64> {
    reference
        .zip_with(dropped, |a, b| a - b)
        .data
        .iter()
        .map(|&v| v as f64 * 1000.0)
        .collect()
}

/// The closed-form bound on a measured drop (Appendix A): `2 Z_error` evaluated at the
/// dropped distance `Z + drop`, um.
pub fn drop_bound_um(setup: &StereoSetup, drop_um: f64) -> f64 {
    metric_error_um(
        setup.z_error_at_um(setup.working_distance_mm + drop_um / 1000.0),
        MAPS_PER_METRIC,
    )
}

/// Mean and (population) standard deviation of the finite values.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let finite: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    let n = finite.len().max(1) as f64;
    let mean = finite.iter().sum::<f64>() / n;
    let var = finite.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sensor_and_pixel_forms_agree() {
        let f_px = focal_length_px(35.0, 3.1);
        let a = z_error_um(600.0, 676.0, f_px, 0.063, 0.064);
        let b = z_error_sensor_um(600.0, 676.0, 35.0, 3.1, 0.063, 0.064);
        assert!((a - b).abs() < 1e-9, "{a} {b}");
    }

    #[test]
    fn manifest_calibration_agrees() {
        let c = Calibration {
            baseline_mm: 676.0,
            focal_length_px: 11328.0,
            working_distance_mm: 600.0,
            reprojection_error_px: 0.064,
            interpolation_error_px: 0.063,
            pixel_size_um: None,
            subset_px: None,
            step_px: None,
            file: None,
        };
        let s = StereoSetup::from_calibration(&c);
        assert!((s.z_error_um() - c.z_error_um()).abs() < 1e-12);
    }

    #[test]
    fn validate_names_the_field() {
        let mut s = StereoSetup::TABLE_2_1_35MM;
        assert!(s.validate().is_ok());
        s.baseline_mm = -1.0;
        assert_eq!(s.validate().unwrap_err().field, "baseline_mm");
        s.baseline_mm = 1.0;
        s.reprojection_error_px = f64::NAN;
        assert_eq!(s.validate().unwrap_err().field, "reprojection_error_px");
    }

    #[test]
    fn window_is_normalised() {
        for sigma in [1.0, 9.0] {
            let w = gaussian_window(55, sigma);
            assert_eq!(w.len(), 55);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(w[27] > w[26] && (w[26] - w[28]).abs() < 1e-15);
        }
        // normpdf(-27:27) sums to 1 within 1e-8: the appendix's dot product is a mean.
        let raw: f64 = (-27..=27)
            .map(|k: i32| (-0.5 * (k * k) as f64).exp() / std::f64::consts::TAU.sqrt())
            .sum();
        assert!((raw - 1.0).abs() < 1e-8, "{raw}");
    }

    #[test]
    fn reconstruction_centres_match_the_appendix_loop() {
        let (c, v) = reconstruct(&vec![1.0; 2126], &gaussian_window(55, 1.0), 5);
        // MATLAB i = 28:5:2098 (1-based) -> 27, 32, ..., 2097.
        assert_eq!(c.first(), Some(&27));
        assert_eq!(c.last(), Some(&2097));
        assert_eq!(c.len(), 415);
        assert!(v.iter().all(|x| (x - 1.0).abs() < 1e-12));
    }

    #[test]
    fn truncated_std_factor() {
        assert!((truncated_normal_std(2.0) - 0.879_6).abs() < 1e-3);
        assert!((truncated_normal_std(8.0) - 1.0).abs() < 1e-6);
        let mut r = SplitMix64::new(1);
        let v: Vec<f64> = (0..200_000).map(|_| r.truncated_normal(2.0)).collect();
        let (m, s) = mean_std(&v);
        assert!(m.abs() < 0.01 && (s - truncated_normal_std(2.0)).abs() < 0.01);
        assert!(v.iter().all(|x| x.abs() <= 2.0));
    }
}
