//! Transfer functions: stored value -> colour and extinction, as one lookup table that the
//! GPU shader and the CPU reference both index the same way.

use serde::{Deserialize, Serialize};

use crate::figures::colormap::Colormap;
use crate::render::volume::Quantizer;

/// Entries of the lookup table spanning the quantiser's range (0.39 um apart over the
/// default 400 um).
pub const LUT_LEN: usize = 1024;

/// How samples along a ray combine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Front-to-back emission-absorption.
    #[default]
    Composite,
    /// Maximum intensity projection over visible samples.
    Mip,
    /// Minimum intensity projection over visible samples.
    Minip,
}

impl Mode {
    pub fn code(self) -> u32 {
        match self {
            Mode::Composite => 0,
            Mode::Mip => 1,
            Mode::Minip => 2,
        }
    }
}

/// One control point of a general piecewise-linear transfer function.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TfPoint {
    pub value_um: f64,
    /// sRGB colour, 0-1.
    pub color: [f32; 3],
    /// Opacity per `opacity_ref_mm` of ray, 0-1.
    pub opacity: f64,
}

/// A transfer function as the render spec states it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransferSpec {
    pub colormap: Colormap,
    /// Values mapped to the two ends of the colormap (um).
    pub range_um: [f64; 2],
    /// `[center, half_width]` in um: values within are hidden (the "enhanced" volumes).
    pub hidden_band_um: Option<[f64; 2]>,
    /// Opacity of a visible value over `opacity_ref_mm` of ray.
    pub opacity: f64,
    /// Ray length the opacities refer to (mm); extinction is derived from it, so the look
    /// does not change with the sampling step.
    pub opacity_ref_mm: f64,
    /// Piecewise-linear opacity multiplier `[value_um, factor]`, e.g. to fade the middle.
    pub opacity_curve: Option<Vec<[f64; 2]>>,
    /// A general piecewise-linear TF; when given it replaces colormap, opacity and curve
    /// (the hidden band still applies).
    pub points: Option<Vec<TfPoint>>,
    pub mode: Mode,
}

impl Default for TransferSpec {
    fn default() -> Self {
        TransferSpec {
            colormap: Colormap::CoolWarm,
            range_um: [-200.0, 200.0],
            hidden_band_um: None,
            opacity: 0.5,
            opacity_ref_mm: 0.24,
            opacity_curve: None,
            points: None,
            mode: Mode::Composite,
        }
    }
}

fn piecewise(points: &[[f64; 2]], x: f64) -> f64 {
    match points {
        [] => 1.0,
        [p] => p[1],
        _ => {
            if x <= points[0][0] {
                return points[0][1];
            }
            for w in points.windows(2) {
                let (a, b) = (w[0], w[1]);
                if x <= b[0] {
                    let t = if b[0] > a[0] {
                        (x - a[0]) / (b[0] - a[0])
                    } else {
                        1.0
                    };
                    return a[1] + t * (b[1] - a[1]);
                }
            }
            points[points.len() - 1][1]
        }
    }
}

/// Opacity over `ref_mm` -> extinction per mm.
pub fn sigma_from_opacity(opacity: f64, ref_mm: f64) -> f64 {
    let a = opacity.clamp(0.0, 0.999_999);
    -(1.0 - a).ln() / ref_mm
}

impl TransferSpec {
    /// Whether a value (um) falls in the hidden band.
    pub fn hidden(&self, value_um: f64) -> bool {
        self.hidden_band_um
            .is_some_and(|[c, w]| (value_um - c).abs() <= w)
    }

    /// Colour (sRGB 0-1) and extinction (1/mm) of a value in um.
    pub fn eval(&self, value_um: f64) -> ([f32; 3], f64) {
        if self.hidden(value_um) {
            return ([0.0; 3], 0.0);
        }
        if let Some(points) = &self.points {
            let col = |c: usize| {
                let p: Vec<[f64; 2]> = points
                    .iter()
                    .map(|p| [p.value_um, p.color[c] as f64])
                    .collect();
                piecewise(&p, value_um) as f32
            };
            let op: Vec<[f64; 2]> = points.iter().map(|p| [p.value_um, p.opacity]).collect();
            return (
                [col(0), col(1), col(2)],
                sigma_from_opacity(piecewise(&op, value_um), self.opacity_ref_mm),
            );
        }
        let [lo, hi] = self.range_um;
        let t = if hi > lo {
            (value_um - lo) / (hi - lo)
        } else {
            0.5
        };
        let color = self.colormap.sample(t.clamp(0.0, 1.0) as f32);
        let factor = self
            .opacity_curve
            .as_deref()
            .map_or(1.0, |c| piecewise(c, value_um));
        (
            color,
            sigma_from_opacity(self.opacity * factor.clamp(0.0, 1.0), self.opacity_ref_mm),
        )
    }

    /// The lookup table over `quant`'s range: `[r, g, b, sigma_per_mm]` per entry.
    pub fn lut(&self, quant: &Quantizer) -> Vec<[f32; 4]> {
        (0..LUT_LEN)
            .map(|e| {
                let v_mm =
                    quant.lo_mm + (quant.hi_mm - quant.lo_mm) * e as f64 / (LUT_LEN - 1) as f64;
                let (c, s) = self.eval(v_mm * 1000.0);
                [c[0], c[1], c[2], s as f32]
            })
            .collect()
    }
}

/// The LUT entry of a stored integer (`q >= 1`); the shader computes exactly this.
#[inline]
pub fn lut_index(q: u16) -> usize {
    ((q as u32 - 1) * (LUT_LEN as u32 - 1) + 32767) as usize / 65534
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::Preset;

    #[test]
    fn hidden_band_hides_only_the_band() {
        let tf = TransferSpec {
            hidden_band_um: Some([0.0, 30.0]),
            ..TransferSpec::default()
        };
        assert_eq!(tf.eval(29.0).1, 0.0);
        assert_eq!(tf.eval(-29.0).1, 0.0);
        assert!(tf.eval(31.0).1 > 0.0);
        assert!(tf.eval(-31.0).1 > 0.0);
        let lut = tf.lut(&Quantizer::HEIGHTS);
        let q = Quantizer::HEIGHTS;
        assert_eq!(lut[lut_index(q.quantize(0.029))][3], 0.0);
        assert!(lut[lut_index(q.quantize(0.0315))][3] > 0.0);
    }

    /// Hidden or not, through the LUT, of the stored integer `q`.
    fn lut_hides(lut: &[[f32; 4]], q: u16) -> bool {
        lut[lut_index(q)][3] == 0.0
    }

    #[test]
    fn hidden_band_edges_are_inclusive() {
        for (preset, c) in [(Preset::Enhanced, 0.0), (Preset::Thickness, 60.0)] {
            let tf = preset.spec().transfer;
            assert_eq!(tf.hidden_band_um, Some([c, 30.0]), "{preset:?}");
            for edge in [c - 30.0, c + 30.0] {
                assert_eq!(tf.eval(edge).1, 0.0, "{preset:?}: {edge} um is in the band");
            }
            for outside in [c - 30.01, c + 30.01] {
                assert!(tf.eval(outside).1 > 0.0, "{preset:?}: {outside} um shows");
            }
        }
    }

    /// The LUT entries and stored integers either side of each band edge. Entry `e` stands
    /// for `lo + (hi - lo) e / 1023`; an entry is hidden when that value is in the band, so a
    /// band edge falls half way between two entries (0.39 um apart) and a stored value is
    /// shown the way its nearest entry is.
    #[test]
    fn hidden_band_edges_at_the_lut_entries() {
        // (preset, quantiser, [first hidden entry, last hidden entry],
        //  [first hidden q, last hidden q], their values in um)
        let cases = [
            // -30.303 | -29.912 ... 29.912 | 30.303 um
            (
                Preset::Enhanced,
                Quantizer::HEIGHTS,
                [435, 588],
                [27836u16, 37700u16],
                [-30.1035, 30.1035],
            ),
            // 29.814 | 30.205 ... 89.638 | 90.029 um
            (
                Preset::Thickness,
                Quantizer {
                    lo_mm: -0.1,
                    hi_mm: 0.3,
                },
                [333, 485],
                [21302, 31102],
                [30.0150, 89.8312],
            ),
        ];
        for (preset, quant, [e0, e1], [q0, q1], [v0, v1]) in cases {
            let spec = preset.spec();
            let [lo, hi] = spec.quant_range_um.unwrap_or([-200.0, 200.0]);
            assert_eq!((lo / 1000.0, hi / 1000.0), (quant.lo_mm, quant.hi_mm));
            let lut = spec.transfer.lut(&quant);
            let hidden: Vec<usize> = (0..LUT_LEN).filter(|&e| lut[e][3] == 0.0).collect();
            assert_eq!(
                (hidden[0], hidden[hidden.len() - 1], hidden.len()),
                (e0, e1, e1 - e0 + 1),
                "{preset:?}: hidden entries"
            );
            assert!(lut[e0 - 1][3] > 0.0 && lut[e1 + 1][3] > 0.0);
            // Stored integers: the last visible, first hidden, last hidden, first visible.
            assert!(!lut_hides(&lut, q0 - 1), "{preset:?}: q {}", q0 - 1);
            assert!(lut_hides(&lut, q0), "{preset:?}: q {q0}");
            assert!(lut_hides(&lut, q1), "{preset:?}: q {q1}");
            assert!(!lut_hides(&lut, q1 + 1), "{preset:?}: q {}", q1 + 1);
            for (q, v) in [(q0, v0), (q1, v1)] {
                assert!(
                    (quant.value_mm(q) * 1000.0 - v).abs() < 1e-3,
                    "{preset:?}: q {q}"
                );
            }
            // Values just inside the band quantise to hidden integers.
            let c = spec.transfer.hidden_band_um.map_or(0.0, |b| b[0]);
            for v_um in [c - 29.75, c + 29.75] {
                let q = quant.quantize((v_um / 1000.0) as f32);
                assert!(lut_hides(&lut, q), "{preset:?}: {v_um} um (q {q})");
            }
        }
    }

    #[test]
    fn lut_index_spans_the_table() {
        assert_eq!(lut_index(1), 0);
        assert_eq!(lut_index(65535), LUT_LEN - 1);
        assert_eq!(lut_index(32768), 512);
    }

    #[test]
    fn opacity_to_extinction() {
        let s = sigma_from_opacity(0.5, 0.24);
        assert!(((-s * 0.24).exp() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn piecewise_points() {
        let tf = TransferSpec {
            points: Some(vec![
                TfPoint {
                    value_um: 0.0,
                    color: [0.0, 0.0, 1.0],
                    opacity: 0.0,
                },
                TfPoint {
                    value_um: 100.0,
                    color: [1.0, 0.0, 0.0],
                    opacity: 0.5,
                },
            ]),
            ..TransferSpec::default()
        };
        let (c, s) = tf.eval(50.0);
        assert_eq!(c, [0.5, 0.0, 0.5]);
        assert!((s - sigma_from_opacity(0.25, 0.24)).abs() < 1e-12);
        assert_eq!(tf.eval(-10.0).1, 0.0);
    }
}
