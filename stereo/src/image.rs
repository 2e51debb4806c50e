//! Grey images as the correlation sees them: one f32 per pixel, row-major, x fastest.

use std::path::Path;

use crate::error::{Result, StereoError};

/// A grey image. Values keep the file's scale (0-255 for 8 bit, 0-65535 for 16 bit): the
/// correlation criterion is invariant to offset and scale, so 12-bit data in 16-bit files
/// needs no rescaling.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl GrayImage {
    /// An image of `width` x `height` filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> GrayImage {
        GrayImage {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// Pixel (x, y); the caller keeps them in range.
    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Reads an 8- or 16-bit grey (or colour, turned to luma) TIFF or PNG, and refuses an
    /// image with nothing to correlate: blank (one value) or mostly saturated.
    pub fn read(path: &Path) -> Result<GrayImage> {
        let img = GrayImage::read_any(path)?;
        img.check_usable()
            .map_err(|msg| StereoError::image(path, msg))?;
        Ok(img)
    }

    /// [`GrayImage::read`] without the texture checks: for masks, where one value is fine.
    pub fn read_any(path: &Path) -> Result<GrayImage> {
        let reader = image::ImageReader::open(path)
            .map_err(|source| StereoError::Io {
                path: path.to_path_buf(),
                source,
            })?
            .with_guessed_format()
            .map_err(|source| StereoError::Io {
                path: path.to_path_buf(),
                source,
            })?;
        let img = reader
            .decode()
            .map_err(|e| StereoError::image(path, format!("cannot decode: {e}")))?;
        let (width, height) = (img.width() as usize, img.height() as usize);
        let data: Vec<f32> = match img {
            image::DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(f32::from).collect(),
            image::DynamicImage::ImageLuma16(b) => {
                b.into_raw().into_iter().map(f32::from).collect()
            }
            other => other
                .into_luma16()
                .into_raw()
                .into_iter()
                .map(f32::from)
                .collect(),
        };
        Ok(GrayImage {
            width,
            height,
            data,
        })
    }

    /// Why an image cannot be correlated at all, if it cannot.
    pub fn check_usable(&self) -> std::result::Result<(), String> {
        if self.width < 8 || self.height < 8 {
            return Err(format!(
                "image is {} x {} px, too small",
                self.width, self.height
            ));
        }
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for &v in &self.data {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if hi <= lo {
            return Err(format!("image is blank (every pixel is {lo})"));
        }
        let at_max = self.data.iter().filter(|&&v| v == hi).count();
        if at_max * 2 > self.data.len() {
            return Err(format!(
                "image is saturated ({:.0}% of the pixels at the maximum {hi})",
                100.0 * at_max as f64 / self.data.len() as f64
            ));
        }
        Ok(())
    }
}
