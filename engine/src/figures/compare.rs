//! Image comparison for tests: a per-channel tolerance and a bound on differing pixels; on
//! failure an `expected | difference | actual` PNG is written beside the test output.

use std::path::Path;

/// How two RGBA8 images differ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diff {
    /// Largest absolute difference of any colour channel (0-255).
    pub max_channel: u8,
    /// Pixels with any channel differing by more than the tolerance.
    pub over_tolerance: usize,
    pub pixels: usize,
}

/// Compares two straight RGBA8 images of the same size.
pub fn diff(expected: &[u8], actual: &[u8], tolerance: u8) -> Diff {
    let mut d = Diff {
        max_channel: 0,
        over_tolerance: 0,
        pixels: expected.len() / 4,
    };
    for (e, a) in expected.chunks_exact(4).zip(actual.chunks_exact(4)) {
        let m = (0..4).map(|c| e[c].abs_diff(a[c])).max().unwrap_or(0);
        d.max_channel = d.max_channel.max(m);
        if m > tolerance {
            d.over_tolerance += 1;
        }
    }
    if expected.len() != actual.len() {
        d.over_tolerance = d.pixels.max(actual.len() / 4);
    }
    d
}

/// Passes when at most `max_fraction` of the pixels differ by more than `tolerance` in any
/// channel. On failure writes `<fail_png>` (expected | 8x amplified difference | actual)
/// and returns a message naming it.
pub fn check(
    expected: &[u8],
    actual: &[u8],
    width: u32,
    height: u32,
    tolerance: u8,
    max_fraction: f64,
    fail_png: &Path,
) -> Result<Diff, String> {
    let d = diff(expected, actual, tolerance);
    let allowed = (max_fraction * d.pixels as f64).floor() as usize;
    if d.over_tolerance <= allowed && expected.len() == actual.len() {
        return Ok(d);
    }
    let (w, h) = (width as usize, height as usize);
    let mut strip = vec![0u8; 3 * w * h * 4];
    for y in 0..h {
        for x in 0..w {
            let k = (y * w + x) * 4;
            let row = y * 3 * w;
            for c in 0..4 {
                let e = expected.get(k + c).copied().unwrap_or(0);
                let a = actual.get(k + c).copied().unwrap_or(0);
                strip[(row + x) * 4 + c] = e;
                strip[(row + 2 * w + x) * 4 + c] = a;
                strip[(row + w + x) * 4 + c] = if c == 3 {
                    255
                } else {
                    e.abs_diff(a).saturating_mul(8)
                };
            }
        }
    }
    if let Some(dir) = fail_png.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let saved = image::RgbaImage::from_raw(3 * width, height, strip)
        .map(|img| img.save(fail_png).is_ok())
        .unwrap_or(false);
    Err(format!(
        "{} of {} pixels differ by more than {tolerance} (allowed {allowed}); max channel difference {}; {}",
        d.over_tolerance,
        d.pixels,
        d.max_channel,
        if saved {
            format!(
                "expected | difference | actual written to {}",
                fail_png.display()
            )
        } else {
            "could not write the comparison image".into()
        }
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, f: impl Fn(usize, usize) -> [u8; 4]) -> Vec<u8> {
        let mut v = Vec::with_capacity(w * h * 4);
        for y in 0..h {
            for x in 0..w {
                v.extend_from_slice(&f(x, y));
            }
        }
        v
    }

    #[test]
    fn identical_images_pass_and_perturbed_ones_fail() {
        let a = image(40, 30, |x, y| [x as u8 * 5, y as u8 * 7, 100, 255]);
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("fail.png");
        let d = check(&a, &a, 40, 30, 2, 0.0, &out).unwrap();
        assert_eq!((d.max_channel, d.over_tolerance), (0, 0));
        // A within-tolerance change everywhere passes; a 10x10 blotch does not.
        let b = image(40, 30, |x, y| [x as u8 * 5 + 1, y as u8 * 7, 100, 255]);
        assert!(check(&a, &b, 40, 30, 2, 0.0, &out).is_ok());
        let c = image(40, 30, |x, y| {
            let base = [x as u8 * 5, y as u8 * 7, 100, 255];
            if (10..20).contains(&x) && (5..15).contains(&y) {
                [base[0], base[1], 160, 255]
            } else {
                base
            }
        });
        let e = check(&a, &c, 40, 30, 2, 0.05, &out).unwrap_err();
        assert!(
            e.contains("100 of 1200 pixels differ by more than 2"),
            "{e}"
        );
        assert!(out.exists(), "the comparison strip must be written");
        let strip = image::open(&out).unwrap();
        assert_eq!((strip.width(), strip.height()), (120, 30));
        // ...but passes when the bound allows that many pixels.
        assert!(check(&a, &c, 40, 30, 2, 0.09, &out).is_ok());
    }
}
