//! ImageJ/Fiji TIFF stack: one page per layer, one channel per file.
//!
//! The first page's `ImageDescription` is ImageJ's: `ImageJ=1.11a`, `images=`, `slices=`,
//! `unit=mm`, `spacing=` (z step), `loop=false`, `min=` / `max=` (display range), and for
//! 8/16-bit a straight-line calibration (`cf=0`, `c0`, `c1`, `vunit=mm`) so Fiji shows
//! millimetres; lines starting `stereoct_` record the channel, the origin and the no-data
//! value. `XResolution` / `YResolution` are pixels per millimetre, `ResolutionUnit` none.
//!
//! ImageJ reads a stack whose description says `images=N` as N images stored back to back
//! from the first page's strip, ignoring the other pages' directories; so all pixel data
//! is written contiguously after the first directory's values, one strip per page, and the
//! directories of all pages follow it. Every page is still a complete baseline TIFF page for
//! other readers. Samples are in the machine's byte order, which the header declares.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use tiff::encoder::{DirectoryEncoder, Rational, TiffEncoder, TiffKindStandard};
use tiff::tags::{ResolutionUnit, Tag};

use super::stage::{Staging, close};
use super::{Ctx, Encoding, ExportError, Format, Order, Volume, channel_meaning, num};

fn tiff_err(path: &Path) -> impl Fn(tiff::TiffError) -> ExportError + '_ {
    move |e| ExportError::Tiff {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Pixels per millimetre for a pixel of `spacing_mm`, as the reduced fraction
/// `10^6 / round(spacing_um * 1000)` (0.24 mm gives 25 / 6).
fn per_mm(spacing_mm: f64) -> Rational {
    let n = 1_000_000u64;
    let d = (spacing_mm * 1e6).round().clamp(1.0, f64::from(u32::MAX)) as u64;
    let (mut a, mut b) = (n, d);
    while b != 0 {
        (a, b) = (b, a % b);
    }
    Rational {
        n: (n / a) as u32,
        d: (d / a) as u32,
    }
}

/// One volume as one stack.
pub(crate) fn write(ctx: &Ctx, vol: &mut Volume, stage: &mut Staging) -> Result<(), ExportError> {
    let path = vol.file.clone();
    let page = ctx.layer_bytes(vol) as u64;
    // Pixel data, plus generous room for the directories (about 200 bytes a page).
    let needed = page * ctx.nz as u64 + 4096 + 256 * ctx.nz as u64;
    if needed > u64::from(u32::MAX) {
        return Err(ExportError::TooLarge {
            path,
            format: Format::Tiff,
            what: format!(
                "{needed} bytes exceed a classic TIFF's 4 GiB; export fewer layers or use \
                 nrrd or raw"
            ),
        });
    }
    let mut w = stage.create(&path, true)?;
    write_stack(ctx, vol, &mut w, page)?;
    close(w, &path)?;
    Ok(())
}

fn description(ctx: &Ctx, vol: &Volume) -> String {
    let [_, _, sz] = ctx.spacing_mm;
    let [ox, oy, oz] = ctx.origin_mm;
    let mut d = format!(
        "ImageJ=1.11a\nimages={nz}\nslices={nz}\nunit=mm\nspacing={}\nloop=false\n",
        num(sz),
        nz = ctx.nz
    );
    match vol.enc {
        Encoding::F32 => {
            if let Some((lo, hi)) = vol.data_range_mm {
                d.push_str(&format!("min={}\nmax={}\n", num(lo), num(hi)));
            }
        }
        Encoding::Mask => d.push_str("min=0\nmax=255\n"),
        Encoding::Quant {
            lo_mm, max, scale, ..
        } => {
            let step = 1.0 / scale;
            d.push_str(&format!(
                "cf=0\nc0={}\nc1={}\nvunit=mm\nmin=1\nmax={max}\n",
                num(lo_mm - step),
                num(step)
            ));
        }
    }
    d.push_str(&format!("stereoct_channel={}\n", vol.channel));
    d.push_str(&format!(
        "stereoct_meaning={}\n",
        channel_meaning(vol.channel)
    ));
    d.push_str(&format!("stereoct_layers={}..{}\n", ctx.first, ctx.last));
    d.push_str(&format!(
        "stereoct_origin_mm={},{},{}\n",
        num(ox),
        num(oy),
        num(oz)
    ));
    d.push_str(&format!("stereoct_values={}\n", vol.enc.describe()));
    d.push_str(&format!(
        "stereoct_no_data={}\n",
        match vol.enc {
            Encoding::F32 => "NaN",
            Encoding::Mask => "none",
            Encoding::Quant { .. } => "0",
        }
    ));
    d
}

/// The tags every page carries; strip offsets and counts are the caller's.
fn page_tags(
    dir: &mut DirectoryEncoder<'_, &mut BufWriter<File>, TiffKindStandard>,
    ctx: &Ctx,
    vol: &Volume,
    page: u64,
) -> Result<(), tiff::TiffError> {
    let bits: u16 = (vol.enc.bytes() * 8) as u16;
    let sample_format: u16 = if matches!(vol.enc, Encoding::F32) {
        3
    } else {
        1
    };
    let res_x = per_mm(ctx.spacing_mm[0]);
    let res_y = per_mm(ctx.spacing_mm[1]);
    dir.write_tag(Tag::NewSubfileType, 0u32)?;
    dir.write_tag(Tag::ImageWidth, u32::try_from(ctx.nx)?)?;
    dir.write_tag(Tag::ImageLength, u32::try_from(ctx.ny)?)?;
    dir.write_tag(Tag::BitsPerSample, bits)?;
    dir.write_tag(Tag::Compression, 1u16)?;
    dir.write_tag(Tag::PhotometricInterpretation, 1u16)?;
    dir.write_tag(Tag::SamplesPerPixel, 1u16)?;
    dir.write_tag(Tag::RowsPerStrip, u32::try_from(ctx.ny)?)?;
    dir.write_tag(Tag::StripByteCounts, u32::try_from(page)?)?;
    dir.write_tag(Tag::XResolution, res_x)?;
    dir.write_tag(Tag::YResolution, res_y)?;
    dir.write_tag(Tag::ResolutionUnit, ResolutionUnit::None)?;
    dir.write_tag(Tag::SampleFormat, sample_format)?;
    Ok(())
}

fn write_stack(
    ctx: &Ctx,
    vol: &mut Volume,
    w: &mut BufWriter<File>,
    page: u64,
) -> Result<(), ExportError> {
    let path = vol.file.clone();
    let te = tiff_err(&path);
    let mut enc = TiffEncoder::new(w).map_err(&te)?;
    let first_strip = {
        let mut dir = enc.image_directory().map_err(&te)?;
        let desc = description(ctx, vol);
        dir.write_tag(Tag::ImageDescription, desc.as_str())
            .map_err(&te)?;
        page_tags(&mut dir, ctx, vol, page).map_err(&te)?;
        let mut first = None;
        ctx.stream(vol, Order::Native, &path, |b| {
            let at = dir.write_data(b).map_err(&te)?;
            first.get_or_insert(at);
            Ok(())
        })?;
        let first = first.unwrap_or(0);
        if (first + page * ctx.nz as u64) % 2 == 1 {
            // Directories start on a word boundary.
            dir.write_data(&[0u8][..]).map_err(&te)?;
        }
        let first = u32::try_from(first).map_err(|e| te(e.into()))?;
        dir.write_tag(Tag::StripOffsets, first).map_err(&te)?;
        dir.finish().map_err(&te)?;
        u64::from(first)
    };
    for k in 1..ctx.nz as u64 {
        let mut dir = enc.image_directory().map_err(&te)?;
        page_tags(&mut dir, ctx, vol, page).map_err(&te)?;
        let at = u32::try_from(first_strip + k * page).map_err(|e| te(e.into()))?;
        dir.write_tag(Tag::StripOffsets, at).map_err(&te)?;
        dir.finish().map_err(&te)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use tiff::decoder::Decoder;
    use tiff::decoder::ifd::Value;
    use tiff::tags::Tag;

    use super::super::tests::{HOLE, NX, NY, NZ, assert_thickness_f32, fixture, idx, k};
    use super::super::{Dtype, Format};
    use super::per_mm;

    #[test]
    fn pixels_per_mm_are_reduced_fractions() {
        let r = |s: f64| {
            let q = per_mm(s);
            (q.n, q.d)
        };
        assert_eq!(r(0.24), (25, 6));
        assert_eq!(r(0.06), (50, 3));
        assert_eq!(r(0.1), (10, 1));
        assert_eq!(r(0.048), (125, 6));
    }

    /// Every page's tags, checked; returns the strip offsets, the byte order and the bytes.
    fn pages(
        path: &std::path::Path,
        bits: u32,
        sample_format: u32,
    ) -> (String, Vec<usize>, Vec<u8>) {
        let bytes = std::fs::read(path).unwrap();
        let mut d = Decoder::new(std::io::Cursor::new(bytes.clone())).unwrap();
        let desc = d.get_tag_ascii_string(Tag::ImageDescription).unwrap();
        let mut strips = Vec::new();
        loop {
            assert_eq!(d.dimensions().unwrap(), (NX as u32, NY as u32));
            assert_eq!(d.get_tag_u32(Tag::BitsPerSample).unwrap(), bits);
            assert_eq!(d.get_tag_u32(Tag::SampleFormat).unwrap(), sample_format);
            assert_eq!(d.get_tag_u32(Tag::SamplesPerPixel).unwrap(), 1);
            assert_eq!(d.get_tag_u32(Tag::Compression).unwrap(), 1);
            assert_eq!(d.get_tag_u32(Tag::RowsPerStrip).unwrap(), NY as u32);
            assert_eq!(d.get_tag(Tag::XResolution).unwrap(), Value::Rational(25, 6));
            assert_eq!(d.get_tag(Tag::YResolution).unwrap(), Value::Rational(25, 6));
            assert_eq!(d.get_tag_u32(Tag::ResolutionUnit).unwrap(), 1);
            let page = (NX * NY) as u32 * bits / 8;
            assert_eq!(d.get_tag_u32_vec(Tag::StripByteCounts).unwrap(), [page]);
            let offsets = d.get_tag_u32_vec(Tag::StripOffsets).unwrap();
            assert_eq!(offsets.len(), 1);
            strips.push(offsets[0] as usize);
            if !d.more_images() {
                break;
            }
            d.next_image().unwrap();
        }
        assert_eq!(strips.len(), NZ);
        (desc, strips, bytes)
    }

    #[test]
    fn f32_stack_description_tags_and_contiguous_pages() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Tiff, "t.tif", |_| {});
        let (desc, strips, bytes) = pages(&out, 32, 3);
        assert!(
            desc.starts_with(
                "ImageJ=1.11a\nimages=2\nslices=2\nunit=mm\nspacing=0.06\nloop=false\n"
            ),
            "{desc:?}"
        );
        // The data's min and max (1 and 124 um, as the store's f32 stats) as display range.
        let key = |k: &str| -> f64 {
            let l = desc.lines().find_map(|l| l.strip_prefix(k)).unwrap();
            l.parse().unwrap()
        };
        assert!(
            (key("min=") - f64::from(0.001f32)).abs() < 1e-11,
            "{desc:?}"
        );
        assert!(
            (key("max=") - f64::from(0.124f32)).abs() < 1e-11,
            "{desc:?}"
        );
        assert!(
            desc.contains("stereoct_origin_mm=1.5,-2.25,0.12\n"),
            "{desc:?}"
        );
        assert!(desc.contains("stereoct_layers=3..4\n"), "{desc:?}");
        assert!(desc.contains("stereoct_no_data=NaN\n"), "{desc:?}");
        let page = NX * NY * 4;
        assert_eq!(
            strips[1],
            strips[0] + page,
            "ImageJ reads the pages back to back"
        );
        // Samples in the byte order the header declares.
        let little = match &bytes[..4] {
            b"II*\0" => true,
            b"MM\0*" => false,
            other => panic!("{other:?}"),
        };
        let mut le = Vec::new();
        for c in bytes[strips[0]..strips[0] + NZ * page].chunks_exact(4) {
            let c: [u8; 4] = c.try_into().unwrap();
            let v = if little {
                f32::from_le_bytes(c)
            } else {
                f32::from_be_bytes(c)
            };
            le.extend_from_slice(&v.to_le_bytes());
        }
        assert_thickness_f32(&le);
    }

    #[test]
    fn u8_stack_carries_a_straight_line_calibration() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Tiff, "c.tiff", |o| {
            o.dtype = Some(Dtype::U8);
            o.range_um = Some((0.0, 254.0));
        });
        let (desc, strips, bytes) = pages(&out, 8, 1);
        // value = c0 + c1 p with p = 1 at 0 mm.
        for line in [
            "cf=0",
            "c0=-0.001",
            "c1=0.001",
            "vunit=mm",
            "min=1",
            "max=255",
            "stereoct_no_data=0",
        ] {
            assert!(desc.lines().any(|l| l == line), "{line} in {desc:?}");
        }
        assert_eq!(strips[1], strips[0] + NX * NY);
        let data = &bytes[strips[0]..strips[0] + NX * NY * NZ];
        for (x, y, z) in [(0, 0, 0), (3, 0, 0), (0, 2, 0), (1, 1, 1), (3, 2, 1)] {
            assert_eq!(u32::from(data[idx(x, y, z)]), 1 + k(x, y, z));
        }
        assert_eq!(data[idx(HOLE.0, HOLE.1, HOLE.2)], 0);
    }
}
