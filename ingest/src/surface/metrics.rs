//! Build variance metrics (chapter 3), per layer N and grid point:
//!
//! - powder layer thickness   `T_N = Zu_N - Zf_(N-1) + dZ_platform`
//! - material densification   `D_N = Zu_N - Zf_N`
//! - fused layer thickness    `F_N = T_N - D_N`
//! - incremental build height `H_N = H_(N-1) + F_N`, `H_0 = 0`
//!
//! `Zf_0` is the platform surface. NaN ("no data") propagates through every formula, and
//! through H for the rest of the build: a point that lost its height once never gets a
//! silently reset one.

use crate::Map2;

/// The derived maps of one layer (mm).
#[derive(Debug, Clone, PartialEq)]
pub struct Metrics {
    pub thickness: Map2,
    pub densification: Map2,
    pub fused_thickness: Map2,
    pub height: Map2,
}

/// The layer below: its fused surface and build height (the platform and zeros for the
/// first layer).
#[derive(Debug, Clone, PartialEq)]
pub struct Below {
    pub fused: Map2,
    pub height: Map2,
}

/// Computes one layer's metrics. `thickness` replaces the computed T where a measured
/// powder-thickness map is given. Arithmetic is in f64, rounded once to f32.
pub fn compute(
    unfused: &Map2,
    fused: &Map2,
    below: &Below,
    platform_drop_mm: f64,
    thickness: Option<&Map2>,
) -> Metrics {
    let n = unfused.data.len();
    let (nx, ny) = (unfused.nx, unfused.ny);
    let mut t = Vec::with_capacity(n);
    let mut d = Vec::with_capacity(n);
    let mut f = Vec::with_capacity(n);
    let mut h = Vec::with_capacity(n);
    for k in 0..n {
        let zu = unfused.data[k] as f64;
        let zf = fused.data[k] as f64;
        let tk = match thickness {
            Some(m) => m.data[k] as f64,
            None => zu - below.fused.data[k] as f64 + platform_drop_mm,
        };
        let dk = zu - zf;
        let fk = tk - dk;
        t.push(tk as f32);
        d.push(dk as f32);
        f.push(fk as f32);
        h.push((below.height.data[k] as f64 + fk) as f32);
    }
    let map = |data| Map2 { nx, ny, data };
    Metrics {
        thickness: map(t),
        densification: map(d),
        fused_thickness: map(f),
        height: map(h),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(v: &[f32]) -> Map2 {
        Map2 {
            nx: v.len(),
            ny: 1,
            data: v.to_vec(),
        }
    }

    #[test]
    fn formulas_exactly() {
        // Values are multiples of 1/1024 so every step is exact in f32 and f64.
        let below = Below {
            fused: m(&[0.0, -0.0625, 0.125]),
            height: m(&[0.5, 0.25, 0.0]),
        };
        let zu = m(&[0.03125, 0.0, -0.0078125]);
        let zf = m(&[-0.09375, -0.125, -0.0078125]);
        let r = compute(&zu, &zf, &below, 0.0625, None);
        assert_eq!(r.thickness.data, vec![0.09375, 0.125, -0.0703125]);
        assert_eq!(r.densification.data, vec![0.125, 0.125, 0.0]);
        assert_eq!(r.fused_thickness.data, vec![-0.03125, 0.0, -0.0703125]);
        assert_eq!(r.height.data, vec![0.46875, 0.25, -0.0703125]);
        // F = Zf_N - Zf_(N-1) + dZ, the identity the dissertation gives for H.
        for k in 0..3 {
            let direct = zf.data[k] - below.fused.data[k] + 0.0625;
            assert_eq!(r.fused_thickness.data[k], direct);
        }
    }

    #[test]
    fn nan_propagates_and_height_never_resets() {
        let below = Below {
            fused: m(&[0.0, f32::NAN]),
            height: m(&[f32::NAN, 0.0]),
        };
        let r = compute(&m(&[0.0, 0.0]), &m(&[0.0, 0.0]), &below, 0.06, None);
        assert!(r.height.data[0].is_nan(), "a lost height must stay lost");
        assert!(r.thickness.data[1].is_nan() && r.fused_thickness.data[1].is_nan());
        assert!(r.height.data[1].is_nan());
        assert_eq!(r.densification.data, vec![0.0, 0.0]);
    }

    #[test]
    fn measured_thickness_replaces_computed() {
        let below = Below {
            fused: m(&[0.0]),
            height: m(&[0.0]),
        };
        let r = compute(&m(&[0.5]), &m(&[0.25]), &below, 0.0625, Some(&m(&[0.125])));
        assert_eq!(r.thickness.data, vec![0.125]);
        assert_eq!(r.fused_thickness.data, vec![-0.125]);
    }

    #[test]
    fn maps_keep_their_shape() {
        let map = |nx, ny, v| Map2::filled(nx, ny, v);
        let below = Below {
            fused: map(2, 3, 0.0),
            height: map(2, 3, 0.0),
        };
        let r = compute(&map(2, 3, 0.0), &map(2, 3, 0.0), &below, 0.0625, None);
        for out in [
            &r.thickness,
            &r.densification,
            &r.fused_thickness,
            &r.height,
        ] {
            assert_eq!((out.nx, out.ny, out.data.len()), (2, 3, 6));
        }
    }

    #[test]
    fn no_data_in_any_input_reaches_exactly_the_maps_built_from_it() {
        let below = Below {
            fused: m(&[0.0, 0.0, 0.0]),
            height: m(&[0.0, 0.0, 0.0]),
        };
        // Point 0: no unfused height; point 1: no fused height; point 2: intact.
        let zu = m(&[f32::NAN, 0.0, 0.0]);
        let zf = m(&[0.0, f32::NAN, 0.0]);
        let r = compute(&zu, &zf, &below, 0.0625, None);
        assert!(r.thickness.data[0].is_nan() && r.densification.data[0].is_nan());
        assert!(r.fused_thickness.data[0].is_nan() && r.height.data[0].is_nan());
        // T does not use the fused surface of this layer.
        assert_eq!(r.thickness.data[1], 0.0625);
        assert!(r.densification.data[1].is_nan() && r.fused_thickness.data[1].is_nan());
        assert!(r.height.data[1].is_nan());
        assert_eq!(r.height.data[2], 0.0625);
        // A measured thickness with a gap: T, F and H lose the point, D does not.
        let measured = m(&[0.125, f32::NAN, 0.125]);
        let r = compute(
            &m(&[0.0; 3]),
            &m(&[0.0; 3]),
            &below,
            0.0625,
            Some(&measured),
        );
        assert!(r.thickness.data[1].is_nan() && r.fused_thickness.data[1].is_nan());
        assert!(r.height.data[1].is_nan());
        assert_eq!(r.densification.data, vec![0.0; 3]);
        assert_eq!(r.height.data[2], 0.125);
    }

    #[test]
    fn height_is_rounded_to_f32_once() {
        // F = dZ = 2^-24 + 2^-50. Rounded to f32 first, F is 2^-24 and 1 + 2^-24 is a tie
        // that rounds to even, 1.0; rounded once, 1 + F lies above the tie: 1 + 2^-23.
        let drop = 2f64.powi(-24) + 2f64.powi(-50);
        let below = Below {
            fused: m(&[0.0]),
            height: m(&[1.0]),
        };
        let r = compute(&m(&[0.0]), &m(&[0.0]), &below, drop, None);
        assert_eq!(r.height.data, vec![1.0 + 2f32.powi(-23)]);
        assert_eq!(r.fused_thickness.data, vec![2f32.powi(-24)]);
    }
}
