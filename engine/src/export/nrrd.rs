//! NRRD (`NRRD0004`), attached (`.nrrd`: header, blank line, data) or detached (`.nhdr`
//! naming its `.raw` / `.raw.gz` data file), one channel per file.
//!
//! Sizes are `NX NY NZ` (fastest first). Spacing and origin go in `space directions` and
//! `space origin` with `space: left-posterior-superior` and millimetre `space units`: VTK's
//! reader and 3D Slicer honour these, while plain `spacings` would put VTK's origin at 0.
//! The value mapping is a comment and `stereoct_*` key/value pairs.

use std::io::Write;

use flate2::Compression;
use flate2::write::GzEncoder;

use super::stage::{Staging, close, put};
use super::{Ctx, Encoding, ExportError, Order, Volume, channel_meaning, io_err, num};

/// gzip level of `--gzip`: see the note on vti's level.
const GZIP_LEVEL: u32 = 1;

/// One volume: a header with its data attached, or a header and a detached data file.
pub(crate) fn write(ctx: &Ctx, vol: &mut Volume, stage: &mut Staging) -> Result<(), ExportError> {
    let header_path = vol.file.clone();
    let data_name = vol
        .extra
        .as_ref()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned());
    let text = header_text(ctx, vol, data_name.as_deref());
    match vol.extra.clone() {
        Some(data_path) => {
            let w = stage.create(&data_path, false)?;
            let w = write_data(ctx, vol, w, &data_path)?;
            close(w, &data_path)?;
            stage.write_text(&header_path, &text)?;
        }
        None => {
            let mut w = stage.create(&header_path, true)?;
            put(&mut w, text.as_bytes(), &header_path)?;
            let w = write_data(ctx, vol, w, &header_path)?;
            close(w, &header_path)?;
        }
    }
    Ok(())
}

/// Streams the voxels (gzip-compressed with `--gzip`) and hands the writer back.
fn write_data<W: Write>(
    ctx: &Ctx,
    vol: &mut Volume,
    w: W,
    path: &std::path::Path,
) -> Result<W, ExportError> {
    if ctx.gzip {
        let mut z = GzEncoder::new(w, Compression::new(GZIP_LEVEL));
        ctx.stream(vol, Order::Little, path, |b| put(&mut z, b, path))?;
        z.finish().map_err(io_err(path))
    } else {
        let mut w = w;
        ctx.stream(vol, Order::Little, path, |b| put(&mut w, b, path))?;
        Ok(w)
    }
}

fn header_text(ctx: &Ctx, vol: &Volume, data_file: Option<&str>) -> String {
    let ty = match vol.enc.type_name() {
        "float32" => "float",
        other => other,
    };
    let [sx, sy, sz] = ctx.spacing_mm;
    let [ox, oy, oz] = ctx.origin_mm;
    let mut h = String::new();
    h.push_str("NRRD0004\n");
    h.push_str("# Complete NRRD file format specification at:\n");
    h.push_str("# http://teem.sourceforge.net/nrrd/format.html\n");
    h.push_str(&format!(
        "# stereoct {} ({}), layers {}..{}\n",
        vol.channel,
        channel_meaning(vol.channel),
        ctx.first,
        ctx.last
    ));
    h.push_str(&format!("# value mapping: {}\n", vol.enc.describe()));
    h.push_str(&format!("type: {ty}\n"));
    h.push_str("dimension: 3\n");
    h.push_str("space: left-posterior-superior\n");
    h.push_str(&format!("sizes: {} {} {}\n", ctx.nx, ctx.ny, ctx.nz));
    h.push_str(&format!(
        "space directions: ({},0,0) (0,{},0) (0,0,{})\n",
        num(sx),
        num(sy),
        num(sz)
    ));
    h.push_str("kinds: domain domain domain\n");
    h.push_str("endian: little\n");
    h.push_str(&format!(
        "encoding: {}\n",
        if ctx.gzip { "gzip" } else { "raw" }
    ));
    h.push_str(&format!(
        "space origin: ({},{},{})\n",
        num(ox),
        num(oy),
        num(oz)
    ));
    h.push_str("space units: \"mm\" \"mm\" \"mm\"\n");
    h.push_str(&format!("stereoct_channel:={}\n", vol.channel));
    h.push_str(&format!("stereoct_layers:={}..{}\n", ctx.first, ctx.last));
    h.push_str(&format!("stereoct_value_mapping:={}\n", vol.enc.describe()));
    match vol.enc {
        Encoding::Quant {
            lo_mm, hi_mm, max, ..
        } => {
            h.push_str("stereoct_value_unit:=mm\n");
            h.push_str(&format!(
                "stereoct_range_mm:={} {}\nstereoct_stored_range:=1 {max}\n",
                num(lo_mm),
                num(hi_mm)
            ));
            h.push_str("stereoct_no_data:=0\n");
        }
        Encoding::F32 => {
            h.push_str("stereoct_value_unit:=mm\n");
            h.push_str("stereoct_no_data:=NaN\n");
        }
        Encoding::Mask => h.push_str("stereoct_values:=0 powder, 255 part\n"),
    }
    match data_file {
        Some(name) => h.push_str(&format!("data file: {name}\n")),
        None => h.push('\n'),
    }
    h
}
