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
