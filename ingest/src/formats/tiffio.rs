//! Gridded maps and images as TIFF (and PNG for masks): float32 height maps in mm, 8-bit
//! masks and camera images.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Cursor, Read, Seek, Write};
use std::path::Path;

use tiff::ColorType;
use tiff::decoder::{Decoder, DecodingResult};
use tiff::encoder::{TiffEncoder, colortype};

use crate::error::{IngestError, Limits, Result};
use crate::{Grid, Map2, Mask2};

/// An 8-bit single-band raster (a mask or a grayscale camera image).
#[derive(Debug, Clone, PartialEq)]
pub struct Gray8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

fn tiff_err(path: &Path, e: tiff::TiffError) -> IngestError {
    match e {
        tiff::TiffError::IoError(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
            IngestError::format(path, "not a readable TIFF: the file is truncated")
        }
        tiff::TiffError::IoError(source) => IngestError::io(path, source),
        tiff::TiffError::LimitsExceeded => IngestError::Limits {
            path: path.to_path_buf(),
            msg: "TIFF asks for more memory than allowed to decode it".into(),
        },
        other => IngestError::format(path, format!("not a readable TIFF: {other}")),
    }
}

fn open(path: &Path) -> Result<BufReader<File>> {
    File::open(path)
        .map(BufReader::new)
        .map_err(|e| IngestError::io(path, e))
}

/// Refuses a raster whose claimed size is over `limits`, before anything is allocated for it.
fn check_size(path: &Path, w: u32, h: u32, limits: &Limits) -> Result<(usize, usize)> {
    let (w, h) = (w as usize, h as usize);
    if w > limits.max_side || h > limits.max_side || w.saturating_mul(h) > limits.max_samples {
        return Err(IngestError::Limits {
            path: path.to_path_buf(),
            msg: format!("image of {w} x {h} samples is larger than allowed"),
        });
    }
    Ok((w, h))
}

fn open_decoder<R: Read + Seek>(
    path: &Path,
    reader: R,
    limits: &Limits,
) -> Result<(Decoder<R>, usize, usize)> {
    let mut dec = Decoder::new(reader).map_err(|e| tiff_err(path, e))?;
    let (w, h) = dec.dimensions().map_err(|e| tiff_err(path, e))?;
    let (w, h) = check_size(path, w, h, limits)?;
    let mut tl = tiff::decoder::Limits::default();
    tl.decoding_buffer_size = limits.max_samples.saturating_mul(4);
    Ok((dec.with_limits(tl), w, h))
}

fn band_check<R: Read + Seek>(path: &Path, dec: &mut Decoder<R>, want: &str) -> Result<u8> {
    match dec.colortype().map_err(|e| tiff_err(path, e))? {
        ColorType::Gray(bits) => Ok(bits),
        other => Err(IngestError::format(
            path,
            format!(
                "expected one band of {want}, found {} ({other:?})",
                describe_bands(other)
            ),
        )),
    }
}

fn describe_bands(c: ColorType) -> &'static str {
    match c {
        ColorType::RGB(_) | ColorType::YCbCr(_) | ColorType::Lab(_) => "3 bands",
        ColorType::RGBA(_) | ColorType::CMYK(_) => "4 bands",
        ColorType::GrayA(_) => "2 bands",
        ColorType::Palette(_) => "a palette image",
        _ => "a multi-band image",
    }
}

/// Reads a float32 height map that must match `grid` exactly.
pub fn read_f32_map(path: &Path, grid: &Grid, limits: &Limits) -> Result<Map2> {
    decode_f32_map(path, open(path)?, grid, limits)
}

/// [`read_f32_map`] on bytes already in memory (`path` only names them in errors).
pub fn parse_f32_map(path: &Path, bytes: &[u8], grid: &Grid, limits: &Limits) -> Result<Map2> {
    decode_f32_map(path, Cursor::new(bytes), grid, limits)
}

fn decode_f32_map<R: Read + Seek>(
    path: &Path,
    reader: R,
    grid: &Grid,
    limits: &Limits,
) -> Result<Map2> {
    let (mut dec, w, h) = open_decoder(path, reader, limits)?;
    if (w, h) != (grid.nx, grid.ny) {
        return Err(IngestError::format(
            path,
            format!(
                "map is {w} x {h} but the grid is {} x {} (nx x ny)",
                grid.nx, grid.ny
            ),
        ));
    }
    band_check(path, &mut dec, "32-bit float")?;
    match dec.read_image().map_err(|e| tiff_err(path, e))? {
        DecodingResult::F32(data) if data.len() == w * h => Ok(Map2 { nx: w, ny: h, data }),
        other => Err(unexpected(path, "32-bit float", w * h, &other)),
    }
}

/// The error for decoded samples that are not `count` samples of kind `want`.
fn unexpected(path: &Path, want: &str, count: usize, got: &DecodingResult) -> IngestError {
    let (kind, n) = match got {
        DecodingResult::U8(v) => ("8-bit unsigned", v.len()),
        DecodingResult::U16(v) => ("16-bit unsigned", v.len()),
        DecodingResult::U32(v) => ("32-bit unsigned", v.len()),
        DecodingResult::U64(v) => ("64-bit unsigned", v.len()),
        DecodingResult::F32(v) => ("32-bit float", v.len()),
        DecodingResult::F64(v) => ("64-bit float", v.len()),
        DecodingResult::I8(v) => ("8-bit signed", v.len()),
        DecodingResult::I16(v) => ("16-bit signed", v.len()),
        DecodingResult::I32(v) => ("32-bit signed", v.len()),
        DecodingResult::I64(v) => ("64-bit signed", v.len()),
        _ => ("another sample type", 0),
    };
    let msg = if kind == want {
        format!("expected {count} {want} samples, found {n}")
    } else {
        format!("expected {want} samples, found {kind}")
    };
    IngestError::format(path, msg)
}

/// Reads an 8-bit grayscale TIFF or PNG of any size (within `limits`).
pub fn read_gray8(path: &Path, limits: &Limits) -> Result<Gray8> {
    decode_gray8(path, open(path)?, limits)
}

/// [`read_gray8`] on bytes already in memory; `path` names them in errors and its extension
/// says whether they are a PNG or a TIFF, as for a file.
pub fn parse_gray8(path: &Path, bytes: &[u8], limits: &Limits) -> Result<Gray8> {
    decode_gray8(path, Cursor::new(bytes), limits)
}

fn decode_gray8<R: BufRead + Seek>(path: &Path, reader: R, limits: &Limits) -> Result<Gray8> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if ext.as_deref() == Some("png") {
        return decode_png_gray8(path, reader, limits);
    }
    let (mut dec, w, h) = open_decoder(path, reader, limits)?;
    band_check(path, &mut dec, "8-bit gray")?;
    match dec.read_image().map_err(|e| tiff_err(path, e))? {
        DecodingResult::U8(data) if data.len() == w * h => Ok(Gray8 {
            width: w,
            height: h,
            data,
        }),
        other => Err(unexpected(path, "8-bit unsigned", w * h, &other)),
    }
}

fn decode_png_gray8<R: BufRead + Seek>(path: &Path, reader: R, limits: &Limits) -> Result<Gray8> {
    let png_err = |e: image::ImageError| match e {
        image::ImageError::Limits(e) => IngestError::Limits {
            path: path.to_path_buf(),
            msg: format!("PNG: {e}"),
        },
        e => IngestError::format(path, format!("not a readable PNG: {e}")),
    };
    let mut reader = image::ImageReader::with_format(reader, image::ImageFormat::Png);
    // The crate's memory cap stays; the sides are ours, checked as it reads the header.
    let side = u32::try_from(limits.max_side).unwrap_or(u32::MAX);
    let mut il = image::Limits::default();
    il.max_image_width = Some(side);
    il.max_image_height = Some(side);
    reader.limits(il);
    let dec = reader.into_decoder().map_err(png_err)?;
    let (w, h) = image::ImageDecoder::dimensions(&dec);
    let (w, h) = check_size(path, w, h, limits)?;
    match image::DynamicImage::from_decoder(dec).map_err(png_err)? {
        image::DynamicImage::ImageLuma8(g) => Ok(Gray8 {
            width: w,
            height: h,
            data: g.into_raw(),
        }),
        other => Err(IngestError::format(
            path,
            format!("expected an 8-bit grayscale PNG, found {:?}", other.color()),
        )),
    }
}

/// Reads a geometry mask that must match `grid` (non-zero = part).
pub fn read_mask(path: &Path, grid: &Grid, limits: &Limits) -> Result<Mask2> {
    on_grid(path, read_gray8(path, limits)?, grid)
}

/// [`read_mask`] on bytes already in memory (see [`parse_gray8`]).
pub fn parse_mask(path: &Path, bytes: &[u8], grid: &Grid, limits: &Limits) -> Result<Mask2> {
    on_grid(path, parse_gray8(path, bytes, limits)?, grid)
}

fn on_grid(path: &Path, g: Gray8, grid: &Grid) -> Result<Mask2> {
    if (g.width, g.height) != (grid.nx, grid.ny) {
        return Err(IngestError::format(
            path,
            format!(
                "mask is {} x {} but the grid is {} x {} (nx x ny)",
                g.width, g.height, grid.nx, grid.ny
            ),
        ));
    }
    Ok(Mask2 {
        nx: g.width,
        ny: g.height,
        data: g.data,
    })
}

fn create(path: &Path) -> Result<BufWriter<File>> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
    }
    File::create(path)
        .map(BufWriter::new)
        .map_err(|e| IngestError::io(path, e))
}

fn finish(path: &Path, mut w: BufWriter<File>) -> Result<()> {
    w.flush().map_err(|e| IngestError::io(path, e))
}

/// Writes a float32 map (mm) as a one-band TIFF.
pub fn write_f32_map(path: &Path, map: &Map2) -> Result<()> {
    let mut w = create(path)?;
    TiffEncoder::new(&mut w)
        .and_then(|mut enc| {
            enc.write_image::<colortype::Gray32Float>(map.nx as u32, map.ny as u32, &map.data)
        })
        .map_err(|e| tiff_err(path, e))?;
    finish(path, w)
}

/// Writes an 8-bit one-band TIFF.
pub fn write_gray8(path: &Path, width: usize, height: usize, data: &[u8]) -> Result<()> {
    let mut w = create(path)?;
    TiffEncoder::new(&mut w)
        .and_then(|mut enc| enc.write_image::<colortype::Gray8>(width as u32, height as u32, data))
        .map_err(|e| tiff_err(path, e))?;
    finish(path, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(nx: usize, ny: usize) -> Grid {
        Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx,
            ny,
        }
    }

    #[test]
    fn f32_round_trip_keeps_nan() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.tif");
        let mut m = Map2::filled(5, 3, 0.125);
        m.set(2, 1, f32::NAN);
        m.set(4, 2, -0.0625);
        write_f32_map(&p, &m).unwrap();
        let back = read_f32_map(&p, &grid(5, 3), &Limits::default()).unwrap();
        assert!(back.get(2, 1).is_nan());
        assert_eq!(back.get(4, 2), -0.0625);
        assert_eq!(back.get(0, 0), 0.125);
    }

    #[test]
    fn wrong_size_type_and_bands_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.tif");
        write_f32_map(&p, &Map2::filled(5, 3, 0.0)).unwrap();
        let e = read_f32_map(&p, &grid(6, 3), &Limits::default()).unwrap_err();
        assert!(
            e.to_string().contains("map is 5 x 3 but the grid is 6 x 3"),
            "{e}"
        );

        let p8 = dir.path().join("u8.tif");
        write_gray8(&p8, 5, 3, &[0; 15]).unwrap();
        let e = read_f32_map(&p8, &grid(5, 3), &Limits::default()).unwrap_err();
        assert!(
            e.to_string()
                .contains("expected 32-bit float samples, found 8-bit"),
            "{e}"
        );

        let prgb = dir.path().join("rgb.tif");
        let mut f = File::create(&prgb).unwrap();
        TiffEncoder::new(&mut f)
            .unwrap()
            .write_image::<colortype::RGB32Float>(5, 3, &[0.0; 45])
            .unwrap();
        drop(f);
        let e = read_f32_map(&prgb, &grid(5, 3), &Limits::default()).unwrap_err();
        assert!(e.to_string().contains("3 bands"), "{e}");
        assert!(e.to_string().contains("rgb.tif"), "{e}");
    }

    #[test]
    fn not_a_tiff_and_limits() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.tif");
        std::fs::write(&p, b"hello, not a tiff").unwrap();
        let e = read_f32_map(&p, &grid(5, 3), &Limits::default()).unwrap_err();
        assert!(
            e.to_string().contains("junk.tif: not a readable TIFF"),
            "{e}"
        );

        let p = dir.path().join("big.tif");
        write_gray8(&p, 50, 40, &[7; 2000]).unwrap();
        let tight = Limits {
            max_samples: 1000,
            ..Limits::default()
        };
        let e = read_gray8(&p, &tight).unwrap_err();
        assert!(matches!(e, IngestError::Limits { .. }), "{e}");
    }

    #[test]
    fn bytes_read_as_their_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.tif");
        let mut m = Map2::filled(3, 2, 0.5);
        m.set(1, 1, f32::NAN);
        write_f32_map(&p, &m).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let back = parse_f32_map(&p, &bytes, &grid(3, 2), &Limits::default()).unwrap();
        assert_eq!((back.get(0, 1), back.get(2, 0)), (0.5, 0.5));
        assert!(back.get(1, 1).is_nan());
        let e = parse_f32_map(
            &p,
            &bytes[..bytes.len() - 4],
            &grid(3, 2),
            &Limits::default(),
        );
        assert!(
            e.unwrap_err()
                .to_string()
                .contains("m.tif: not a readable TIFF")
        );

        let png = dir.path().join("mask.png");
        image::GrayImage::from_raw(3, 2, vec![9, 0, 1, 2, 3, 4])
            .unwrap()
            .save(&png)
            .unwrap();
        let bytes = std::fs::read(&png).unwrap();
        let mask = parse_mask(&png, &bytes, &grid(3, 2), &Limits::default()).unwrap();
        assert_eq!(mask.data, vec![9, 0, 1, 2, 3, 4]);
        // The extension names the format, as for a file: these bytes are no TIFF.
        let e = parse_gray8(Path::new("mask.tif"), &bytes, &Limits::default()).unwrap_err();
        assert!(
            e.to_string().contains("mask.tif: not a readable TIFF"),
            "{e}"
        );
        let narrow = Limits {
            max_side: 2,
            ..Limits::default()
        };
        let e = parse_gray8(&png, &bytes, &narrow).unwrap_err();
        assert!(matches!(e, IngestError::Limits { .. }), "{e}");
    }

    #[test]
    fn mask_size_checked_and_png_read() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mask.png");
        image::GrayImage::from_raw(4, 2, vec![0, 255, 0, 255, 1, 2, 3, 4])
            .unwrap()
            .save(&p)
            .unwrap();
        let m = read_mask(&p, &grid(4, 2), &Limits::default()).unwrap();
        assert_eq!(m.data, vec![0, 255, 0, 255, 1, 2, 3, 4]);
        let e = read_mask(&p, &grid(4, 3), &Limits::default()).unwrap_err();
        assert!(
            e.to_string()
                .contains("mask is 4 x 2 but the grid is 4 x 3"),
            "{e}"
        );
    }

    #[test]
    fn size_limits_include_their_values() {
        let dir = tempfile::tempdir().unwrap();
        let wide = dir.path().join("wide.tif");
        write_gray8(&wide, 50, 40, &[7; 2000]).unwrap();
        let tall = dir.path().join("tall.tif");
        write_gray8(&tall, 40, 50, &[7; 2000]).unwrap();
        let limits = |max_side, max_samples| Limits {
            max_side,
            max_samples,
            ..Limits::default()
        };
        for p in [&wide, &tall] {
            let g = read_gray8(p, &limits(50, 2000)).unwrap();
            assert_eq!((g.width * g.height, g.data.len()), (2000, 2000));
            // one sample too many, the side of 50 over 49
            for l in [limits(50, 1999), limits(49, 2000)] {
                let e = read_gray8(p, &l).unwrap_err();
                assert!(matches!(e, IngestError::Limits { .. }), "{e}");
            }
        }
        let e = read_gray8(&wide, &limits(49, 2000)).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "{}: image of 50 x 40 samples is larger than allowed (limit exceeded)",
                wide.display()
            )
        );
    }

    #[test]
    fn gray8_round_trip_into_a_new_folder() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/b/g.tif");
        write_gray8(&p, 3, 2, &[1, 2, 3, 4, 5, 6]).unwrap();
        let want = Gray8 {
            width: 3,
            height: 2,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        assert_eq!(read_gray8(&p, &Limits::default()).unwrap(), want);
        let m = dir.path().join("c/m.tif");
        write_f32_map(&m, &Map2::filled(2, 3, 0.25)).unwrap();
        let back = read_f32_map(&m, &grid(2, 3), &Limits::default()).unwrap();
        assert_eq!((back.nx, back.ny, back.data), (2, 3, vec![0.25; 6]));
    }

    #[test]
    fn png_by_extension_in_any_case_and_other_samples_refused() {
        let dir = tempfile::tempdir().unwrap();
        // Windows tools write upper-case extensions
        let p = dir.path().join("MASK.PNG");
        image::GrayImage::from_raw(2, 2, vec![0, 1, 2, 255])
            .unwrap()
            .save_with_format(&p, image::ImageFormat::Png)
            .unwrap();
        assert_eq!(
            read_gray8(&p, &Limits::default()).unwrap().data,
            vec![0, 1, 2, 255]
        );
        let rgb = dir.path().join("rgb.png");
        image::RgbImage::from_raw(1, 1, vec![1, 2, 3])
            .unwrap()
            .save_with_format(&rgb, image::ImageFormat::Png)
            .unwrap();
        let e = read_gray8(&rgb, &Limits::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("expected an 8-bit grayscale PNG, found Rgb8"),
            "{e}"
        );
        let rgba = dir.path().join("rgba.tif");
        let mut f = File::create(&rgba).unwrap();
        TiffEncoder::new(&mut f)
            .unwrap()
            .write_image::<colortype::RGBA8>(2, 1, &[0; 8])
            .unwrap();
        drop(f);
        let e = read_gray8(&rgba, &Limits::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("expected one band of 8-bit gray, found 4 bands"),
            "{e}"
        );
        let map = dir.path().join("map.tif");
        write_f32_map(&map, &Map2::filled(2, 2, 0.5)).unwrap();
        let e = read_gray8(&map, &Limits::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.ends_with("expected 8-bit unsigned samples, found 32-bit float"),
            "{e}"
        );
    }

    #[test]
    fn samples_of_the_wrong_kind_or_count_are_named() {
        let p = Path::new("m.tif");
        let e = unexpected(p, "32-bit float", 4, &DecodingResult::F32(vec![0.0; 3])).to_string();
        assert!(
            e.ends_with("expected 4 32-bit float samples, found 3"),
            "{e}"
        );
        let e = unexpected(p, "32-bit float", 4, &DecodingResult::U16(vec![0; 4])).to_string();
        assert!(
            e.ends_with("expected 32-bit float samples, found 16-bit unsigned"),
            "{e}"
        );
    }

    #[test]
    fn a_truncated_tiff_says_so() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.tif");
        write_f32_map(&p, &Map2::filled(16, 16, 0.5)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let e = parse_f32_map(
            &p,
            &bytes[..bytes.len() / 2],
            &grid(16, 16),
            &Limits::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.ends_with("m.tif: not a readable TIFF: the file is truncated"),
            "{e}"
        );
    }
}
